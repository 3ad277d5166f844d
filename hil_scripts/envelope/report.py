"""The sweep's report: sweep.json, sweep.md, the plots and a scenario file per failing case,
built from the results store once every chunk is in."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from plant_emulator import PlantParams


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
    shift = r.get("shift", "power_on_up")
    lines = [f"# Robustness sweep of the {shift} shift: N = {r['n']}, seed {r['seed']}", "",
             f"The driver: {r.get('manoeuvre', 'the scenario drive-away')}. "
             f"Base scenario `{r['base_scenario']}`, envelope uniform over:", ""]
    lines += [f"- `{k}`: {lo:g} … {hi:g}" for k, (lo, hi) in r["envelope"].items()]
    lim = r["limits"]
    lines += ["", f"Pass: shift completes, inertia phase {lim['inertia_phase_s'][0]}–{lim['inertia_phase_s'][1]} s, "
              f"max slip error ≤ {lim['max_abs_slip_error_rad_s']} rad/s, lock-up jerk ≤ {lim['lockup_jerk_max_m_s3']} m/s³.",
              f"Wall time {r['wall_s']:.1f} s for {len(r['controllers']) * r['n']} shifts "
              f"({r['cluster']}; {r['chunks']} chunks of {r['chunk_cases']} cases, {r['resumed_chunks']} "
              f"taken from an earlier, interrupted run).", "",
              "| controller | pass rate | p50 max err [rad/s] | p95 | max | worst case (params) |", "|---|---|---|---|---|---|"]
    for ctl, c in r["controllers"].items():
        w = c["worst"][0] if c["worst"] else None
        wdesc = ", ".join(f"{k.split('.')[-1]}={v:.3g}" for k, v in w["parameters"].items()) if w else "—"
        f = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
        lines.append(f"| {ctl} | {100 * c['pass_rate']:.1f} % ({c['passed']}/{r['n']}) | {f(c['max_error_p50_rad_s'])} "
                     f"| {f(c['max_error_p95_rad_s'])} | {f(c['max_error_max_rad_s'])} | case {w['case'] if w else '—'}: {wdesc} |")
    lines += ["", "Worst cases re-run alone with the `rerun` command in sweep.json (scenario files under `cases/`)."]
    return "\n".join(lines) + "\n"


def plot_sweep(cases, errors: dict[str, np.ndarray], out: Path, envelope: dict, limit: float):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    finite_all = np.concatenate([e[np.isfinite(e)] for e in errors.values()])
    bins = np.linspace(0, max(float(finite_all.max()) if len(finite_all) else 1.0, limit * 1.1), 40)
    for ctl, e in errors.items():
        ax.hist(e[np.isfinite(e)], bins=bins, alpha=0.5, label=ctl)
    ax.axvline(limit, color="k", ls="--", lw=1, label="limit")
    ax.set_xlabel("max slip tracking error over the inertia phase [rad/s]")
    ax.set_ylabel("cases")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "sweep_hist.png", dpi=90)
    plt.close(fig)
    keys = list(envelope)
    fig, axs = plt.subplots(2, 5, figsize=(18, 7), sharey=True)
    for ax, key in zip(axs.flat, keys):
        x = np.array([c[key] for c in cases])
        for ctl, e in errors.items():
            ax.scatter(x, np.where(np.isfinite(e), e, np.nan), s=4, alpha=0.5, label=ctl)
        ax.axhline(limit, color="k", ls="--", lw=0.8)
        ax.set_xlabel(key)
    axs[0, 0].set_ylabel("max slip error [rad/s]")
    axs[1, 0].set_ylabel("max slip error [rad/s]")
    axs[0, 0].legend(markerscale=3)
    fig.tight_layout()
    fig.savefig(out / "sweep_params.png", dpi=80)
    plt.close(fig)
