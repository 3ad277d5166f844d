"""`tcu-hil replay TRACE --out DIR`: feed the recorded plant frames through the TCU logic,
offline, and compare the commands it computes with the recorded TCU_ValveCmd frames.

Writes DIR/replay.json (max_abs_diff per signal, first_divergence_s: null when none) and
DIR/replay.png (recorded vs replayed valve currents and their difference). A lockstep trace
replayed with the calibration and controller it ran with gives identical commands; with
--calibration FILE it shows how the commands would have differed (open loop: the plant
frames stay the recorded ones). Exit code 0 when identical, 1 when the commands differ.
The bus profile is told from the trace (or --bus-profile); an fd-secoc trace needs the run's
--secoc-key, and then replays to the same bytes, MACs included.
"""
from __future__ import annotations

from pathlib import Path

from dbc.profiles import add_profile_argument
from tcu.phases import CONTROLLERS

from hil_scripts.results.replay_report import run_replay
from hil_scripts.trace.reader import add_trace_argument


def add_parser(sub):
    p = sub.add_parser("replay", help="replay a trace's plant frames through the TCU logic, compare commands",
                       description=__doc__)
    add_trace_argument(p)
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--calibration", help="TCU calibration TOML (default: the shipped one)")
    p.add_argument("--controller", choices=CONTROLLERS,
                   help="controller variant (default: the one TCU_Status reports in the trace)")
    p.add_argument("--mode", choices=("auto", "lockstep", "realtime"), default="auto",
                   help="loop to reproduce (default: lockstep if timestamps are the plant's SimTime)")
    p.add_argument("--timeout-periods", type=int, default=3, help="E2E timeout in cycle times, as the TCU's (default 3)")
    p.add_argument("--no-plots", action="store_true")
    add_profile_argument(p, default=None, none_means="told from the trace")
    p.add_argument("--secoc-key", type=Path, metavar="FILE",
                   help="the run's SecOC key file (profiles with SecOC: the TCU's MACs are made again)")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.timeout_periods < 1:
        raise ValueError(f"--timeout-periods: expected >= 1, got {args.timeout_periods}")
    rep = run_replay(args.trace, args.out, calibration=args.calibration, controller=args.controller,
                     mode=args.mode, timeout_periods=args.timeout_periods, plots=not args.no_plots,
                     bus_profile=args.bus_profile, secoc_key=args.secoc_key)
    md = rep["max_abs_diff"]
    print(f"replay of {' '.join(map(str, args.trace))} ({rep['mode']}, {rep['controller']}): {rep['steps_replayed']} steps, "
          f"{rep['valve_cmd_frames_identical']}/{rep['valve_cmd_frames_compared']} TCU_ValveCmd frames identical")
    print("  max |diff|  " + "  ".join(f"{k} {v:.4g}" for k, v in md.items() if v is not None and k in
                                       ("ValveA_Current", "ValveB_Current", "PressureB_Des", "IntegralState")))
    fd = rep["first_divergence_s"]
    print(f"  first divergence {'none' if fd is None else f'{fd:.3f} s'}; written to {args.out}/replay.json"
          + (", replay.png" if rep.get("figure") else ""))
    return 0 if rep["identical"] else 1

