"""`tcu-hil review TRACE --out DIR`: review a run from its CAN trace alone.

Reads candump -L logs (ours, can-utils' candump, python-can's logger), ASC, BLF and the other
formats python-can reads; decodes with the DBC; finds each shift and its phases; writes
DIR/summary.json (the run-summary schema, mode "review"), DIR/shift_<n>.png per shift and
DIR/report.md (numbers and figures together). A damaged trace is reviewed as far as it goes,
the damage reported. Exit code 0 when every shift in the trace completed, 1 otherwise.

--cycle NAME|FILE: the drive cycle the run drove. The trace has the vehicle's speed, not the
speed trace it followed; given the cycle, the review adds the run's cycle figures (summary.json
`cycle`, DIR/cycle.png), and its exit code is a cycle run's: 0 when the trace reaches the
cycle's end and every shift completed (or was called off).
"""
from __future__ import annotations

from functools import partial
from pathlib import Path

from dbc.profiles import add_profile_argument

from hil_scripts.results.cycle import cycle_exit_code, cycle_line
from hil_scripts.results.format import fmt
from hil_scripts.results.report import resolution_text
from hil_scripts.results.review import review
from hil_scripts.trace.reader import add_trace_argument

_f = partial(fmt, missing="—")


def add_parser(sub):
    p = sub.add_parser("review", help="review a run from its CAN trace (candump -L, ASC, BLF, ...)",
                       description=__doc__)
    add_trace_argument(p)
    p.add_argument("--dbc", type=Path, help="DBC file (default: the shipped dbc/tcu_hil.dbc)")
    p.add_argument("--calibration", help="TCU calibration TOML for the nominal clutch-B model used in the "
                                         "friction energy (default: the shipped one)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_profile_argument(p, default=None, none_means="told from the trace",
                         extra_help=": the one the trace was recorded on")
    p.add_argument("--secoc-key", type=Path, metavar="FILE",
                   help="SecOC key file: verify every MAC and freshness value in the trace (without it, "
                        "secured frames are E2E-checked only and the report says so)")
    p.add_argument("--cycle", metavar="NAME|FILE",
                   help="the drive cycle the run drove (a shipped one, urban or nedc, or its CSV file): adds "
                        "the cycle's figures (speed-trace error, time in gear, gear changes, hunting) and "
                        "cycle.png; the trace has the vehicle's speed, not the one asked for")
    p.add_argument("--shift-schedule", type=Path, metavar="FILE",
                   help="the shift schedule the run used, for the hunting guard's window (default: the shipped one)")
    p.set_defaults(func=run)


def run(args) -> int:
    from plant_emulator.cycle import load_cycle
    cycle = load_cycle(args.cycle) if args.cycle is not None else None  # a bad file: one line, before the trace
    summary, _ = review(args.trace, args.out, dbc=args.dbc, calibration=args.calibration, plots=not args.no_plots,
                        bus_profile=args.bus_profile, secoc_key=args.secoc_key, cycle=cycle,
                        shift_schedule=args.shift_schedule)
    d = summary["trace"]["damage"]
    print(f"review of {' '.join(map(str, args.trace))}: {summary['trace']['frames']} frames, {summary['n_shifts']} shift(s)"
          + (f"; DAMAGED: {d['bad_lines']} bad lines" + (", last line cut" if d['truncated_last_line'] else "")
             + (f", {d['reader_error']}" if d['reader_error'] else "") if d["damaged"] else ""))
    for sh in summary["shifts"]:
        print(f"  shift {sh['index']} at {sh['shift_start_s']:.3f} s: completed {sh['shift_completed']}, inertia "
              f"{_f(sh['inertia_phase_s'], 3)} s, max |slip err| {_f(sh['max_abs_slip_error_rad_s'])} rad/s, RMS "
              f"{_f(sh['rms_slip_error_rad_s'])} rad/s, jerk {_f(sh['lockup_jerk_max_m_s3'], 1)} m/s^3, "
              f"E_B {_f(sh['clutch_b_energy_kj'])} kJ")
    rej = sum(e["crc_errors"] + e["counter_errors"] for e in summary["e2e"].values())
    print(f"  bus profile {summary['bus_profile']}: {resolution_text(summary)}")
    sc = summary["secoc"]
    if sc.get("secured_messages"):
        if sc["verified"]:
            bad = sum(c["mac_errors"] + c["stale"] for c in sc["by_message"].values())
            ok = sum(c["verified"] for c in sc["by_message"].values())
            print(f"  SecOC: {ok} frames verified, {bad} rejected")
        else:
            print(f"  SecOC: not verified: {sc['note']}")
    cy = summary.get("cycle")
    if cy:
        print("  " + cycle_line(cy))
    print(f"  E2E rejections {rej}; written to {args.out}/report.md, summary.json")
    if cy:  # as a cycle run's exit code
        return cycle_exit_code(cy)
    return 0 if summary["shifts"] and all(sh["shift_completed"] for sh in summary["shifts"]) else 1
