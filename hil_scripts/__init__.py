"""tcu-hil: command-line tools around the TCU and plant (sim, run, review, bench...)."""
