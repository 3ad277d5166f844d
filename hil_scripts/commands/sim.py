"""`tcu-hil sim`: offline closed loop (plant + TCU logic in one process, no CAN)."""
from __future__ import annotations

import dataclasses
import json
import time
from functools import partial
from pathlib import Path

import numpy as np

from plant_emulator import load_scenario
from tcu.calibration import load_calibration
from tcu.phases import CONTROLLERS, ControllerKind

from hil_scripts.results.metrics import summarize
from hil_scripts.envelope.cases import draw_cases
from hil_scripts.results.format import fmt
from hil_scripts.results.plots import plot_shift, plot_tracking_comparison
from hil_scripts.sim.batch import simulate_batch, with_overrides
from hil_scripts.sim.closed_loop import SimOptions, simulate

_fmt = partial(fmt, missing="—")
SCENARIOS = ("nominal", "heavy", "light")
# The paper's Fig. 4 (nominal) maxima, rad/s.
PAPER_MAX_ERROR_RAD_S = {"sf": 12.2, "ofb": 14.3, "ofb-int": 7.2}


def add_parser(sub):
    p = sub.add_parser("sim", help="offline closed-loop simulation of the 1->2 upshift (no CAN)",
                       description=__doc__)
    p.add_argument("--scenario", default="nominal", help="shipped scenario name (nominal, heavy, light) or a TOML file")
    p.add_argument("--controller", default="ofb-int", choices=CONTROLLERS)
    p.add_argument("--calibration", help="TCU calibration TOML (default: the shipped one)")
    p.add_argument("--out", type=Path, default=Path("runs/sim"), help="output directory")
    p.add_argument("--compare", action="store_true", help="run 3 controllers x 3 scenarios and write comparison.md/json")
    p.add_argument("--batch", type=int, metavar="N", help="run N parameter variants at once (numpy batch path) and report shifts/s")
    p.add_argument("--seed", type=int, default=1, help="seed of the --batch cases (the sweep's envelope and draw)")
    p.add_argument("--max-duration", type=float, default=SimOptions.max_duration_s, help="give up after this many simulated seconds")
    p.add_argument("--shift", metavar="TYPE",
                   help="the shift to simulate, with the sweep's driver script for it (docs/sweeps.md): "
                        "power_on_up (default: the scenario's drive-away), power_off_up, coast_down, power_on_down")
    p.set_defaults(func=run)


def run(args) -> int:
    cal = load_calibration(args.calibration)
    opts = SimOptions(max_duration_s=args.max_duration)
    if args.shift is not None:
        from hil_scripts.envelope.shift_types import options_for, parse_shift
        shift = parse_shift(args.shift)
        # a downshift comes after the launch's upshift: the record starts a second before it
        opts = options_for(shift, dataclasses.replace(opts, record_pre_s=1.0) if shift.shift_type else opts)
    if args.batch is not None:
        return _batch(args, cal, opts)
    if args.compare:
        return _compare(args, cal, opts)
    params = load_scenario(args.scenario)
    summary, _ = run_one(params, cal, args.controller, opts, args.out)
    _print_summary(summary, args.out)
    return 0 if summary["shift_completed"] else 1


def run_one(params, cal, controller, opts, out: Path, *, plots=True):
    t0 = time.perf_counter()
    rec = simulate(params, cal, ControllerKind.parse(controller), opts)
    wall = time.perf_counter() - t0
    summary = summarize(rec)
    summary["shift_completed"] = bool(summary["shift_completed"] and rec.meta["shift_completed"])
    summary["calibration"] = cal.source
    summary["wall_time_s"] = round(wall, 3)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if plots:
        first = summary["shifts"][0] if summary["shifts"] else None
        plot_shift(rec, first, out / "shift.png", f"{params.name} / {controller} (offline)")
    return summary, rec



def _print_summary(result, out):
    summary = result[0] if isinstance(result, tuple) else result
    print(f"scenario {summary['scenario']}  controller {summary['controller']}  mode {summary['mode']}")
    print(f"  shift completed       {summary['shift_completed']}")
    print(f"  inertia phase         {_fmt(summary['inertia_phase_s'], 3)} s")
    print(f"  max |slip error|      {_fmt(summary['max_abs_slip_error_rad_s'])} rad/s   (paper ofb-int nominal: 7.2)")
    print(f"  RMS slip error        {_fmt(summary['rms_slip_error_rad_s'])} rad/s")
    print(f"  max |p_B est error|   {_fmt(summary['max_abs_pressure_est_error_kpa'], 1)} kPa")
    print(f"  lock-up jerk max      {_fmt(summary['lockup_jerk_max_m_s3'], 1)} m/s^3")
    print(f"  clutch-B energy       {_fmt(summary['clutch_b_energy_kj'], 2)} kJ")
    print(f"  written to {out}/summary.json, {out}/shift.png")


def _compare(args, cal, opts) -> int:
    rows = []
    ok = True
    for scen in SCENARIOS:
        params = load_scenario(scen)
        runs = {}
        for ctl in CONTROLLERS:
            summary, rec = run_one(params, cal, ctl, opts, args.out / f"{scen}_{ctl}")
            runs[ctl] = (rec, summary)
            ok &= summary["shift_completed"]
            rows.append({k: summary.get(k) for k in (
                "scenario", "controller", "shift_completed", "inertia_phase_s", "max_abs_slip_error_rad_s",
                "rms_slip_error_rad_s", "lockup_jerk_max_m_s3", "clutch_b_energy_kj",
                "max_abs_pressure_est_error_kpa")})
            rows[-1]["paper_fig4_max_error_rad_s"] = PAPER_MAX_ERROR_RAD_S[ctl] if scen == "nominal" else None
            print(f"{scen:8s} {ctl:8s} max err {_fmt(summary['max_abs_slip_error_rad_s'])} rad/s  "
                  f"inertia {_fmt(summary['inertia_phase_s'], 3)} s")
        plot_tracking_comparison(runs, args.out / f"tracking_error_{scen}.png",
                                 f"slip tracking error, {scen} scenario (offline)")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "comparison.json").write_text(json.dumps({"runs": rows, "calibration": cal.source}, indent=2) + "\n")
    (args.out / "comparison.md").write_text(comparison_markdown(rows))
    print(f"written to {args.out}/comparison.md, comparison.json, tracking_error_*.png")
    return 0 if ok else 1


def comparison_markdown(rows) -> str:
    head = ("| scenario | controller | shift done | inertia phase [s] | max slip err [rad/s] | paper Fig. 4 [rad/s] "
            "| RMS slip err [rad/s] | lock-up jerk [m/s³] | clutch-B energy [kJ] | max observer err [kPa] |")
    lines = ["# Controller comparison (offline, `tcu-hil sim --compare`)", "",
             "Plant/controller mismatch (docs/plant-model.md) on in every scenario; the controller keeps its nominal calibration.",
             "Paper figures exist for the nominal scenario only (Fig. 4).", "", head,
             "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['controller']} | {'yes' if r['shift_completed'] else 'NO'} | {_fmt(r['inertia_phase_s'], 3)} "
            f"| {_fmt(r['max_abs_slip_error_rad_s'])} | {_fmt(r['paper_fig4_max_error_rad_s'], 1)} "
            f"| {_fmt(r['rms_slip_error_rad_s'])} | {_fmt(r['lockup_jerk_max_m_s3'], 1)} | {_fmt(r['clutch_b_energy_kj'])} "
            f"| {_fmt(r['max_abs_pressure_est_error_kpa'], 1)} |")
    return "\n".join(lines) + "\n"


def _batch(args, cal, opts: SimOptions) -> int:
    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    base = load_scenario(args.scenario)
    # the sweep's envelope and draw (hil_scripts.envelope.cases): case i is the sweep's case i
    cases = draw_cases(args.batch, args.seed)
    variants = [(with_overrides(base, c, name=f"{base.name}-variant{i}"), c) for i, c in enumerate(cases)]
    opts = dataclasses.replace(opts, record_pre_s=0.3)
    res = simulate_batch([p for p, _ in variants], cal, args.controller, opts)
    errs = [s.get("max_abs_slip_error_rad_s") for s in res.summaries]
    errs_ok = [e for e in errs if e is not None]
    done = sum(s["shift_completed"] for s in res.summaries)
    print(f"batch of {args.batch} variants of {base.name}, controller {args.controller}, seed {args.seed}")
    print(f"  shifts completed   {done}/{args.batch}")
    if errs_ok:
        print(f"  max slip error     median {np.median(errs_ok):.2f}  worst {max(errs_ok):.2f} rad/s")
    print(f"  wall time          {res.wall_s:.2f} s for {res.simulated_s:.2f} s simulated")
    print(f"  throughput         {res.shifts_per_s:.2f} shifts/s")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [{"variant": i, "overrides": v, **{k: s.get(k) for k in (
        "shift_completed", "inertia_phase_s", "max_abs_slip_error_rad_s", "rms_slip_error_rad_s",
        "max_abs_pressure_est_error_kpa", "lockup_jerk_max_m_s3", "clutch_b_energy_kj")}}
        for i, ((_, v), s) in enumerate(zip(variants, res.summaries))]
    (args.out / "batch.json").write_text(json.dumps({
        "scenario": base.name, "controller": args.controller, "n": args.batch, "seed": args.seed,
        "shifts_completed": done, "wall_s": res.wall_s, "shifts_per_s": res.shifts_per_s, "variants": rows}, indent=2) + "\n")
    print(f"  written to {args.out}/batch.json")
    return 0 if done == args.batch else 1
