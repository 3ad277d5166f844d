"""`tcu-hil sweep`: Monte Carlo robustness sweep of the three controllers over the operating
and mismatch envelope (the compiled closed-loop driver), on a Dask cluster: a LocalCluster
with one worker per CPU unless --scheduler (or DASK_SCHEDULER_ADDRESS) names one. Results
stream into OUT/results.sqlite; --resume OUT finishes an interrupted sweep. Exit code 0
when every case of the --gate controller passed, 1 when some failed (sweep.md lists them),
2 on bad input."""
from __future__ import annotations

from pathlib import Path

from plant_emulator import load_scenario
from tcu.calibration import load_calibration

from hil_scripts.envelope.cluster import scheduler_address
from hil_scripts.envelope.shift_types import SHIFTS, parse_shift
from hil_scripts.envelope.sweep import run_sweep
from tcu.phases import CONTROLLERS
from hil_scripts.envelope.store import ResultsStore

DEFAULTS = {"n": 200, "seed": 1, "scenario": "nominal", "calibration": None, "shift": "power_on_up"}


def add_parser(sub):
    p = sub.add_parser("sweep", help="Monte Carlo robustness sweep over the operating/mismatch envelope",
                       description=__doc__)
    p.add_argument("--n", type=int, help=f"number of cases, each run with all three controllers (default {DEFAULTS['n']})")
    p.add_argument("--seed", type=int, help=f"seed of the case draw (default {DEFAULTS['seed']})")
    p.add_argument("--scenario", help=f"base scenario the envelope is drawn around (default {DEFAULTS['scenario']})")
    p.add_argument("--calibration", help="TCU calibration TOML (default: the shipped one)")
    p.add_argument("--shift", metavar="TYPE",
                   help=f"the shift type the cases are about, each with its driver's script and pass criteria "
                        f"(docs/sweeps.md): {', '.join(SHIFTS)} (default {DEFAULTS['shift']})")
    p.add_argument("--out", type=Path, default=Path("runs/sweep"))
    p.add_argument("--resume", type=Path, metavar="DIR",
                   help="finish the interrupted sweep in DIR (its N, seed, scenario and calibration; output to DIR)")
    p.add_argument("--gate", default="ofb-int", choices=CONTROLLERS,
                   help="the controller whose cases decide the exit code (default ofb-int, the one the TCU runs)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on this Dask scheduler (default: $DASK_SCHEDULER_ADDRESS, else a LocalCluster)")
    p.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per CPU)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--validation", action="store_true",
                   help="evaluate the calibration on the validation seeds (once per calibration that ships; "
                        "docs/tuning/validation.md): every seed of hil_scripts/envelope/validation_seeds.toml, "
                        "pooled pass rates with their 95 %% Clopper-Pearson interval; with --shift, for that type")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.validation:
        return run_validation(args)
    settings = _settings(args)
    if settings["n"] < 1:
        raise ValueError(f"--n must be >= 1, got {settings['n']}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    out = args.resume or args.out
    base, cal = load_scenario(settings["scenario"]), load_calibration(settings["calibration"])
    rep = run_sweep(base, cal, settings["n"], settings["seed"], out, scheduler=scheduler_address(args.scheduler),
                    workers=args.workers, resume=args.resume is not None, progress=not args.no_progress,
                    sources={"scenario": settings["scenario"], "calibration": settings["calibration"]},
                    shift=parse_shift(settings["shift"]))
    shifts = len(rep["controllers"]) * settings["n"]
    print(f"sweep of the {rep['shift']} shift: {settings['n']} cases x {len(rep['controllers'])} controllers in "
          f"{rep['wall_s']:.1f} s "
          f"({shifts / rep['wall_s']:.1f} shifts/s; {rep['resumed_chunks']} of {rep['chunks']} chunks from before)")
    for ctl, c in rep["controllers"].items():
        print(f"  {ctl:8s} pass {100 * c['pass_rate']:5.1f} %  max err p50 {c['max_error_p50_rad_s']:.2f}  "
              f"p95 {c['max_error_p95_rad_s']:.2f}  max {c['max_error_max_rad_s']:.2f} rad/s")
    print(f"written to {out}/results.sqlite, sweep.json, sweep.md, sweep_hist.png, sweep_params.png, cases/")
    failed = rep["controllers"][args.gate]["failing_cases"]
    if failed:
        print(f"{args.gate}: {len(failed)} of {settings['n']} cases failed (exit 1)")
    return 1 if failed else 0


def run_validation(args) -> int:
    """The validation sweep: one sweep per validation seed (each its own folder and report),
    then the pooled figures (validation.json, validation.md) and the line for the record."""
    import json
    from hil_scripts.envelope.sweep import fingerprint
    from hil_scripts.envelope.validation import load_validation_seeds, rate_text
    for opt in ("n", "seed", "resume"):
        if getattr(args, opt) is not None:
            raise ValueError(f"--{opt}: not with --validation, which takes its seeds and N from "
                             "hil_scripts/envelope/validation_seeds.toml")
    vs = load_validation_seeds()
    scenario = args.scenario or DEFAULTS["scenario"]
    shift = parse_shift(args.shift or DEFAULTS["shift"])
    base, cal = load_scenario(scenario), load_calibration(args.calibration)
    pooled: dict[str, list[int]] = {}
    per_seed = {}
    wall = 0.0
    for seed in vs.seeds:
        rep = run_sweep(base, cal, vs.cases_per_seed, seed, args.out / f"seed_{seed}",
                        scheduler=scheduler_address(args.scheduler), workers=args.workers, resume=False,
                        progress=not args.no_progress, sources={"scenario": scenario, "calibration": args.calibration},
                        shift=shift)
        wall += rep["wall_s"]
        per_seed[seed] = {c: v["passed"] for c, v in rep["controllers"].items()}
        for c, v in rep["controllers"].items():
            pooled.setdefault(c, []).append(v["passed"])
    n = vs.cases_per_seed * len(vs.seeds)
    fp = fingerprint(cal)
    result = {"calibration": cal.source, "calibration_fingerprint": fp, "shift": shift.name, "seeds": list(vs.seeds),
              "cases_per_seed": vs.cases_per_seed, "wall_s": wall, "per_seed_passed": per_seed,
              "pooled": {c: {"passed": sum(v), "n": n, "text": rate_text(sum(v), n)} for c, v in pooled.items()}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "validation.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"| {c} | {r['text']} |" for c, r in result["pooled"].items()]
    (args.out / "validation.md").write_text(
        f"Validation of {cal.source} (fingerprint {fp}), the {shift.name} shift, on seeds {', '.join(map(str, vs.seeds))}, "
        f"{vs.cases_per_seed} cases each:\n\n| controller | pass rate |\n|---|---|\n" + "\n".join(lines) + "\n")
    print(f"validation of calibration {fp}, the {shift.name} shift, on {len(vs.seeds)} seeds x "
          f"{vs.cases_per_seed} cases ({wall:.0f} s):")
    for c, r in result["pooled"].items():
        print(f"  {c:8s} {r['text']}")
    print(f"written to {args.out}/validation.json, validation.md (and a sweep per seed); record it in "
          "docs/tuning/validation.md")
    return 0


def _settings(args) -> dict:
    """N, seed, scenario, calibration: from the options, or with --resume from the store
    (an option given beside --resume must agree with it)."""
    given = {k: getattr(args, k) for k in DEFAULTS}
    if args.resume is None:
        return {k: DEFAULTS[k] if v is None else v for k, v in given.items()}
    store = ResultsStore.open_existing(args.resume)
    try:
        meta = store.meta()
    finally:
        store.close()
    for key, v in given.items():
        if v is not None and v != meta.get(key):
            raise ValueError(f"--{key} {v}: the sweep in {args.resume} has {key} {meta.get(key)!r} (leave it out to resume)")
    return {k: meta.get(k, DEFAULTS[k] if k == "shift" else None) for k in DEFAULTS}
