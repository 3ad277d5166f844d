"""`tcu-hil sweep`: Monte Carlo robustness sweep of the three controllers over the operating
and mismatch envelope (the compiled closed-loop driver). Exit code 0 when every case of the
--gate controller passed, 1 when some failed (sweep.md lists them), 2 on bad input."""
from __future__ import annotations

from pathlib import Path

from plant_emulator import load_scenario
from tcu.calibration import load_calibration

from .sweep import run_sweep


def add_parser(sub):
    p = sub.add_parser("sweep", help="Monte Carlo robustness sweep over the operating/mismatch envelope",
                       description=__doc__)
    p.add_argument("--n", type=int, default=200, help="number of cases (each runs with all three controllers)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenario", default="nominal", help="base scenario the envelope is drawn around")
    p.add_argument("--calibration", help="TCU calibration TOML (default: the shipped one)")
    p.add_argument("--out", type=Path, default=Path("runs/sweep"))
    p.add_argument("--gate", default="ofb-int", choices=("sf", "ofb", "ofb-int"),
                   help="the controller whose cases decide the exit code (default ofb-int, the one the TCU runs)")
    p.add_argument("--jobs", type=int, default=None,
                   help="threads, each stepping a share of the cases (default: one per CPU)")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    if args.jobs is not None and args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    cal = load_calibration(args.calibration)
    rep = run_sweep(load_scenario(args.scenario), cal, args.n, args.seed, args.out, jobs=args.jobs)
    print(f"sweep of {args.n} cases x {len(rep['controllers'])} controllers in {rep['wall_s']:.1f} s "
          f"({len(rep['controllers']) * args.n / rep['wall_s']:.1f} shifts/s, {rep['jobs']} threads)")
    for ctl, c in rep["controllers"].items():
        print(f"  {ctl:8s} pass {100 * c['pass_rate']:5.1f} %  max err p50 {c['max_error_p50_rad_s']:.2f}  "
              f"p95 {c['max_error_p95_rad_s']:.2f}  max {c['max_error_max_rad_s']:.2f} rad/s")
    print(f"written to {args.out}/sweep.json, sweep.md, sweep_hist.png, sweep_params.png, cases/")
    failed = rep["controllers"][args.gate]["failing_cases"]
    if failed:
        print(f"{args.gate}: {len(failed)} of {args.n} cases failed (exit 1)")
    return 1 if failed else 0
