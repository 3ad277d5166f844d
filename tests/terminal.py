"""For tests that press Ctrl-C: start a command as a terminal's foreground job would have it.

A shell starts a background job (``cmd &``, ``nohup``, a CI runner's step) with SIGINT and
SIGQUIT ignored, and an ignored signal stays ignored across exec; Python then installs no
KeyboardInterrupt handler. Under a suite started that way `tcu-hil run` never sees the test's
Ctrl-C, as a background job should not, and the test would measure the shell, not the run.
"""
from __future__ import annotations

import sys

_RESET = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
          "signal.signal(signal.SIGQUIT, signal.SIG_DFL); os.execvp(sys.argv[1], sys.argv[1:])")


def foreground(argv: list[str]) -> list[str]:
    """``argv`` run with SIGINT and SIGQUIT at their defaults, whatever this process ignores."""
    return [sys.executable, "-c", _RESET, *argv]
