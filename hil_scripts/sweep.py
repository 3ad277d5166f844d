"""Monte Carlo robustness sweep over the operating and mismatch envelope, on the closed-loop
driver (compiled plant and TCU logic; each case launches once and forks per controller).

A case passes when the shift completes, the inertia phase lasts 0.40 +- 0.05 s, the max
slip tracking error is <= 15 rad/s and the lock-up jerk stays under LOCKUP_JERK_LIMIT.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from plant_emulator import PlantParams
from tcu.calibration import Calibration

from .batch import set_threads, simulate_batch, with_overrides
from .closed_loop import SimOptions

# The sweep envelope: dotted scenario key -> (low, high), uniform.
ENVELOPE = {
    "vehicle.mass_kg": (1100.0, 2200.0),
    "road.grade_deg": (-5.0, 8.0),
    "engine.torque_scale": (0.8, 1.2),
    "torque_converter.capacity_scale": (0.8, 1.2),
    "driveline.turbine_inertia_kg_m2": (0.03, 0.12),
    "valve_b.gain_scale": (0.85, 1.15),
    "valve_b.tau_s": (0.015, 0.035),
    "valve_b.dead_time_s": (0.0, 0.006),
    "clutch_b.mu_scale": (0.85, 1.1),
    "clutch_b.spring_force_scale": (0.8, 1.3),
}
CONTROLLERS = ("sf", "ofb", "ofb-int")
INERTIA_WINDOW_S = (0.35, 0.45)
MAX_ERROR_LIMIT_RAD_S = 15.0
# A jerk a driver still calls smooth for a 1-2 upshift at full load; the shipped
# scenarios land at 15-45 m/s^3 with the filter of metrics.py.
LOCKUP_JERK_LIMIT_M_S3 = 60.0
WORST_CASES = 5
# The slowest launch (2200 kg, +8 deg, engine x0.8) shifts at ~8 s. The verdict reads up to
# 0.3 s past lock-up (the jerk window, metrics.JERK_WINDOW_S): 0.25 s after the 0.1 s
# lock-up ramp covers it, and each case ends then. The records keep 0.3 s before the shift
# and at most 3 s after its start (a shift takes at most ~0.8 s: fill and torque phase,
# the 0.445 s inertia-phase limit, the lock-up ramp), so memory does not grow with the launch.
SWEEP_OPTIONS = SimOptions(max_duration_s=9.0, after_shift_s=0.25, record_pre_s=0.3, record_cap_s=3.0)
# The per-step rows are kept in float32 before the figures are computed (as since the first
# sweep; tests/data/parity_sweep_n1000_seed1.json.gz was recorded that way).
RECORD_DTYPE = np.float32


def draw_cases(n: int, seed: int) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    cols = {k: rng.uniform(lo, hi, n) for k, (lo, hi) in ENVELOPE.items()}
    return [{k: float(v[i]) for k, v in cols.items()} for i in range(n)]


def verdict(summary: dict) -> list[str]:
    """Reasons a case fails (empty: it passes)."""
    why = []
    if not summary.get("shift_completed"):
        return ["shift not completed"]
    d = summary.get("inertia_phase_s")
    if d is None or not INERTIA_WINDOW_S[0] <= d <= INERTIA_WINDOW_S[1]:
        why.append(f"inertia phase {d} s outside {INERTIA_WINDOW_S}")
    e = summary.get("max_abs_slip_error_rad_s")
    if e is None or e > MAX_ERROR_LIMIT_RAD_S:
        why.append(f"max slip error {e} > {MAX_ERROR_LIMIT_RAD_S} rad/s")
    j = summary.get("lockup_jerk_max_m_s3")
    if j is None or j > LOCKUP_JERK_LIMIT_M_S3:
        why.append(f"lock-up jerk {j} > {LOCKUP_JERK_LIMIT_M_S3} m/s^3")
    return why


def run_sweep(base: PlantParams, cal: Calibration, n: int, seed: int, out: Path,
              controllers=CONTROLLERS, options: SimOptions = SWEEP_OPTIONS,
              jobs: int | None = None) -> dict:
    cases = draw_cases(n, seed)
    params = [with_overrides(base, c, name=f"sweep-{seed}-{i}") for i, c in enumerate(cases)]
    t0 = time.perf_counter()
    jobs = set_threads(jobs)
    res = simulate_batch(params, cal, list(controllers), options, dtype=RECORD_DTYPE, jobs=jobs)
    wall = time.perf_counter() - t0
    report = {"n": n, "seed": seed, "base_scenario": base.name, "calibration": cal.source, "envelope": ENVELOPE,
              "limits": {"inertia_phase_s": INERTIA_WINDOW_S, "max_abs_slip_error_rad_s": MAX_ERROR_LIMIT_RAD_S,
                         "lockup_jerk_max_m_s3": LOCKUP_JERK_LIMIT_M_S3},
              "wall_s": wall, "jobs": jobs, "simulated_s": res.simulated_s, "controllers": {}}
    errors = {}
    out.mkdir(parents=True, exist_ok=True)
    for j, ctl in enumerate(controllers):
        summ = res.summaries[j * n:(j + 1) * n]
        why = [verdict(s) for s in summ]
        err = np.array([s.get("max_abs_slip_error_rad_s") if s.get("max_abs_slip_error_rad_s") is not None else np.inf
                        for s in summ])
        errors[ctl] = err
        order = np.argsort(-err)
        worst = []
        for i in order[:WORST_CASES]:
            path = write_case(out / "cases", ctl, int(i), cases[i], base, seed)
            worst.append({"case": int(i), "max_abs_slip_error_rad_s": float(err[i]), "fails": why[i],
                          "inertia_phase_s": summ[i].get("inertia_phase_s"),
                          "lockup_jerk_max_m_s3": summ[i].get("lockup_jerk_max_m_s3"), "parameters": cases[i],
                          "scenario_file": str(path), "rerun": f"tcu-hil sim --scenario {path} --controller {ctl}"})
        failing = [int(i) for i in range(n) if why[i]]
        for i in failing:
            write_case(out / "cases", ctl, i, cases[i], base, seed)
        finite = err[np.isfinite(err)]
        report["controllers"][ctl] = {
            "pass_rate": 1.0 - len(failing) / n,
            "passed": n - len(failing),
            "max_error_p50_rad_s": float(np.percentile(finite, 50)) if len(finite) else None,
            "max_error_p95_rad_s": float(np.percentile(finite, 95)) if len(finite) else None,
            "max_error_max_rad_s": float(finite.max()) if len(finite) else None,
            "failing_cases": failing,
            "worst": worst,
            # per case, in draw order: for error-vs-parameter studies without re-running
            "results": [{"max_abs_slip_error_rad_s": x.get("max_abs_slip_error_rad_s"),
                         "inertia_phase_s": x.get("inertia_phase_s"),
                         "lockup_jerk_max_m_s3": x.get("lockup_jerk_max_m_s3"),
                         "shift_completed": x.get("shift_completed"), "fails": w} for x, w in zip(summ, why)],
        }
    report["cases"] = cases
    (out / "sweep.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "sweep.md").write_text(sweep_markdown(report))
    plot_sweep(cases, errors, out)
    return report


def write_case(folder: Path, controller: str, i: int, values: dict, base: PlantParams, seed: int) -> Path:
    """A scenario file that re-runs one case alone with `tcu-hil sim --scenario FILE`."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{controller}_case{i:04d}.toml"
    lines = [f"# sweep seed {seed}, case {i} (controller {controller}); base scenario {base.name}",
             "# the base scenario's other values (incl. the mismatch not swept here) are PlantParams defaults",
             "# overridden by the base scenario file; every swept key is written out.",
             f'name = "sweep-{seed}-case{i}"']
    sections: dict[str, list[str]] = {}
    for sec in ("valve_b", "clutch_b"):  # keep the base scenario's mismatch keys that the sweep does not draw
        obj = getattr(base, sec)
        for key in ("gain_scale", "tau_s", "dead_time_s", "mu_scale", "spring_force_scale"):
            if hasattr(obj, key) and f"{sec}.{key}" not in values:
                sections.setdefault(sec, []).append(f"{key} = {float(getattr(obj, key))!r}")
    for key, v in values.items():
        sec, field = key.split(".")
        sections.setdefault(sec, []).append(f"{field} = {v!r}")
    for sec, body in sections.items():
        lines += ["", f"[{sec}]", *body]
    path.write_text("\n".join(lines) + "\n")
    return path


def sweep_markdown(r: dict) -> str:
    lines = [f"# Robustness sweep: N = {r['n']}, seed {r['seed']}", "",
             f"Base scenario `{r['base_scenario']}`, envelope uniform over:", ""]
    lines += [f"- `{k}`: {lo:g} … {hi:g}" for k, (lo, hi) in r["envelope"].items()]
    lim = r["limits"]
    lines += ["", f"Pass: shift completes, inertia phase {lim['inertia_phase_s'][0]}–{lim['inertia_phase_s'][1]} s, "
              f"max slip error ≤ {lim['max_abs_slip_error_rad_s']} rad/s, lock-up jerk ≤ {lim['lockup_jerk_max_m_s3']} m/s³.",
              f"Wall time {r['wall_s']:.1f} s for {len(r['controllers']) * r['n']} shifts "
              f"({r.get('jobs', 1)} threads).", "",
              "| controller | pass rate | p50 max err [rad/s] | p95 | max | worst case (params) |", "|---|---|---|---|---|---|"]
    for ctl, c in r["controllers"].items():
        w = c["worst"][0] if c["worst"] else None
        wdesc = ", ".join(f"{k.split('.')[-1]}={v:.3g}" for k, v in w["parameters"].items()) if w else "—"
        f = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
        lines.append(f"| {ctl} | {100 * c['pass_rate']:.1f} % ({c['passed']}/{r['n']}) | {f(c['max_error_p50_rad_s'])} "
                     f"| {f(c['max_error_p95_rad_s'])} | {f(c['max_error_max_rad_s'])} | case {w['case'] if w else '—'}: {wdesc} |")
    lines += ["", "Worst cases re-run alone with the `rerun` command in sweep.json (scenario files under `cases/`)."]
    return "\n".join(lines) + "\n"


def plot_sweep(cases, errors: dict[str, np.ndarray], out: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    finite_all = np.concatenate([e[np.isfinite(e)] for e in errors.values()])
    bins = np.linspace(0, max(float(finite_all.max()) if len(finite_all) else 1.0, MAX_ERROR_LIMIT_RAD_S * 1.1), 40)
    for ctl, e in errors.items():
        ax.hist(e[np.isfinite(e)], bins=bins, alpha=0.5, label=ctl)
    ax.axvline(MAX_ERROR_LIMIT_RAD_S, color="k", ls="--", lw=1, label="limit")
    ax.set_xlabel("max slip tracking error over the inertia phase [rad/s]")
    ax.set_ylabel("cases")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "sweep_hist.png", dpi=90)
    plt.close(fig)
    keys = list(ENVELOPE)
    fig, axs = plt.subplots(2, 5, figsize=(18, 7), sharey=True)
    for ax, key in zip(axs.flat, keys):
        x = np.array([c[key] for c in cases])
        for ctl, e in errors.items():
            ax.scatter(x, np.where(np.isfinite(e), e, np.nan), s=4, alpha=0.5, label=ctl)
        ax.axhline(MAX_ERROR_LIMIT_RAD_S, color="k", ls="--", lw=0.8)
        ax.set_xlabel(key)
    axs[0, 0].set_ylabel("max slip error [rad/s]")
    axs[1, 0].set_ylabel("max slip error [rad/s]")
    axs[0, 0].legend(markerscale=3)
    fig.tight_layout()
    fig.savefig(out / "sweep_params.png", dpi=80)
    plt.close(fig)
