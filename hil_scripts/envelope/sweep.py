"""Monte Carlo robustness sweep over the operating and mismatch envelope, on the closed-loop
driver (compiled plant and TCU logic; each case launches once and forks per controller).

The cases go out in chunks (CHUNK_CASES, each seeded on its own) as tasks on a Dask
cluster (hil_scripts.envelope.cluster); each finished chunk goes into the results store
(hil_scripts.envelope.store) at once, and the report is built from the store.

A case passes when the shift completes, the inertia phase lasts 0.40 +- 0.05 s, the max
slip tracking error is <= 15 rad/s and the lock-up jerk stays under LOCKUP_JERK_LIMIT.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant_emulator import PlantParams
from tcu.calibration import Calibration
from tcu.phases import CONTROLLERS

from hil_scripts.envelope import cluster
from hil_scripts.sim.batch import simulate_batch, with_overrides
from hil_scripts.sim.closed_loop import SimOptions
from hil_scripts.envelope.cases import CHUNK_CASES, ENVELOPE, chunk_sizes, draw_chunk
from hil_scripts.envelope.report import plot_sweep, sweep_markdown, write_case
from hil_scripts.envelope.shift_types import SHIFTS, ShiftSweep, options_for
from hil_scripts.envelope.verdict import verdict
from hil_scripts.envelope.store import FIELDS, ResultsStore, StoreError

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


@dataclass(frozen=True)
class ChunkTask:
    """One chunk of a sweep, as a worker runs it."""
    base: PlantParams
    cal: Calibration
    seed: int
    chunk: int
    size: int
    controllers: tuple[str, ...] = CONTROLLERS
    options: SimOptions = SWEEP_OPTIONS
    chunk_cases: int = CHUNK_CASES
    shift: str = "power_on_up"  # hil_scripts.envelope.shift_types: its criteria judge the cases


def run_chunk(task: ChunkTask) -> dict:
    """Runs on a worker: the chunk's cases under every controller, one row per case and
    controller (in case order, controller after controller), with the worker and its time."""
    t0 = time.perf_counter()
    first = task.chunk * task.chunk_cases
    cases = draw_chunk(task.seed, task.chunk, task.size)
    params = [with_overrides(task.base, c, name=f"sweep-{task.seed}-{first + i}") for i, c in enumerate(cases)]
    with cluster.compiled_core():
        res = simulate_batch(params, task.cal, list(task.controllers), task.options, dtype=RECORD_DTYPE, jobs=1)
    rows = []
    for j, ctl in enumerate(task.controllers):
        for i, s in enumerate(res.summaries[j * task.size:(j + 1) * task.size]):
            rows.append({"case_index": first + i, "controller": ctl, "parameters": cases[i],
                         **{k: s.get(k) for k in FIELDS}, "fails": verdict(s, SHIFTS[task.shift].criteria)})
    return {"rows": rows, "seconds": time.perf_counter() - t0, "worker": _worker_name()}


def _worker_name() -> str | None:
    try:
        from dask.distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return None


def fingerprint(obj) -> str:
    """What a scenario or calibration loaded to (its file name left out)."""
    if dataclasses.is_dataclass(obj) and hasattr(obj, "source"):
        obj = dataclasses.replace(obj, source="")
    return hashlib.sha256(repr(obj).encode()).hexdigest()[:16]


def sweep_meta(base: PlantParams, cal: Calibration, n: int, seed: int, controllers, sources: dict,
               shift: str = "power_on_up") -> dict:
    return {"n": n, "seed": seed, "chunk_cases": CHUNK_CASES, "controllers": list(controllers), "shift": shift,
            "envelope": ENVELOPE, "scenario": sources.get("scenario", base.name), "calibration": sources.get("calibration"),
            "scenario_fingerprint": fingerprint(base), "calibration_fingerprint": fingerprint(cal)}


def check_resumable(stored: dict, now: dict, folder: Path) -> None:
    for key in ("n", "seed", "chunk_cases", "controllers", "shift", "envelope", "scenario_fingerprint",
                "calibration_fingerprint"):
        a, b = stored.get(key, "power_on_up" if key == "shift" else None), json.loads(json.dumps(now[key]))
        if a != b:
            what = {"scenario_fingerprint": "the scenario now loads to other values",
                    "calibration_fingerprint": "the calibration now loads to other values"}.get(key, f"{key} {b!r}")
            raise StoreError(f"--resume {folder}: the sweep there was started with {key} {a!r}, but {what}")


def run_sweep(base: PlantParams, cal: Calibration, n: int, seed: int, out: Path,
              controllers=CONTROLLERS, options: SimOptions = SWEEP_OPTIONS, *, scheduler: str | None = None,
              workers: int | None = None, resume: bool = False, progress: bool = True,
              sources: dict | None = None, on_chunk=None, shift: ShiftSweep = SHIFTS["power_on_up"]) -> dict:
    """The sweep on a Dask cluster (a LocalCluster unless ``scheduler``), chunk by chunk into
    OUT/results.sqlite, then the report. ``resume``: keep the chunks already in the store
    (it must be the same sweep). ``on_chunk(done, total)`` after each stored chunk. ``shift``:
    the shift type the cases are about (its driver's script and criteria)."""
    controllers = tuple(controllers)
    options = options_for(shift, options)
    meta = sweep_meta(base, cal, n, seed, controllers, sources or {}, shift.name)
    out = Path(out)
    if resume:
        store = ResultsStore.open_existing(out)
        check_resumable(store.meta(), meta, out)
    else:
        shutil.rmtree(out / "cases", ignore_errors=True)  # a previous sweep's case files
        store = ResultsStore.create(out, meta)
    try:
        sizes = chunk_sizes(n)
        done = store.done_chunks()
        todo = [k for k in range(len(sizes)) if k not in done]
        t0 = time.perf_counter()
        with cluster.open_client(scheduler, workers) as client:
            where = cluster.describe(client)
            print(cluster.announce(client), flush=True)
            tasks = [ChunkTask(base, cal, seed, k, sizes[k], controllers, options, shift=shift.name) for k in todo]
            token = fingerprint((meta, time.time_ns()))
            bar = _progress_bar(n, sum(sizes[k] for k in done), progress)
            stored = [len(done)]

            def keep(task: ChunkTask, result: dict) -> None:
                store.add_chunk(task.chunk, result["rows"], result["worker"], result["seconds"])
                stored[0] += 1
                bar.update(task.size)
                if on_chunk is not None:
                    on_chunk(stored[0], len(sizes))

            try:
                cluster.run_tasks(client, run_chunk, tasks, [f"sweep-{token}-chunk-{t.chunk}" for t in tasks], keep)
            finally:
                bar.close()
        wall = time.perf_counter() - t0
        report = build_report(store, base, cal, out, wall, where, len(done), shift)
    finally:
        store.close()
    return report


def _progress_bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="case", desc="sweep", disable=not enabled,
                mininterval=0.5, dynamic_ncols=True)


def build_report(store: ResultsStore, base: PlantParams, cal: Calibration, out: Path, wall: float,
                 where: str, resumed: int, shift: ShiftSweep = SHIFTS["power_on_up"]) -> dict:
    meta = store.meta()
    n, seed, controllers = meta["n"], meta["seed"], meta["controllers"]
    report = {"n": n, "seed": seed, "base_scenario": base.name, "calibration": cal.source, "envelope": ENVELOPE,
              "shift": shift.name, "manoeuvre": shift.about, "limits": shift.criteria.limits(),
              "wall_s": wall, "compute_s": store.chunk_seconds(), "cluster": where,
              "chunks": len(chunk_sizes(n)), "chunk_cases": meta["chunk_cases"], "resumed_chunks": resumed,
              "results_store": str(store.path), "controllers": {}}
    errors, cases = {}, None
    for ctl in controllers:
        rows = store.rows(ctl)
        if len(rows) != n:
            raise StoreError(f"results store {store.path}: {len(rows)} of {n} cases for {ctl}")
        if cases is None:
            cases = [r["parameters"] for r in rows]
        figures = controller_figures(rows)
        why = [r["fails"] for r in rows]
        err = max_errors(rows)
        errors[ctl] = err
        worst = []
        for i in np.argsort(-err, kind="stable")[:WORST_CASES]:
            path = write_case(out / "cases", ctl, int(i), cases[i], base, seed)
            worst.append({"case": int(i), "max_abs_slip_error_rad_s": float(err[i]), "fails": why[i],
                          "inertia_phase_s": rows[i]["inertia_phase_s"],
                          "lockup_jerk_max_m_s3": rows[i]["lockup_jerk_max_m_s3"], "parameters": cases[i],
                          "scenario_file": str(path), "rerun": f"tcu-hil sim --scenario {path} --controller {ctl}"
                                                               + (f" --shift {shift.name}" if shift.shift_type else "")})
        for i in figures["failing_cases"]:
            write_case(out / "cases", ctl, i, cases[i], base, seed)
        report["controllers"][ctl] = {
            **figures,
            "worst": worst,
            # per case, in draw order: for error-vs-parameter studies without re-running
            "results": [{k: r[k] for k in (*FIELDS, "fails")} for r in rows],
        }
    report["cases"] = cases
    (out / "sweep.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "sweep.md").write_text(sweep_markdown(report))
    plot_sweep(cases, errors, out, ENVELOPE, shift.criteria.max_error_rad_s)
    return report


def max_errors(rows: list[dict]) -> np.ndarray:
    """Each case's max slip error (inf where there is none: the shift never got there)."""
    return np.array([np.inf if r["max_abs_slip_error_rad_s"] is None else r["max_abs_slip_error_rad_s"] for r in rows])


def controller_figures(rows: list[dict]) -> dict:
    """Pass rate and max-error statistics of one controller's rows."""
    n = len(rows)
    failing = [i for i, r in enumerate(rows) if r["fails"]]
    err = max_errors(rows)
    finite = err[np.isfinite(err)]
    stat = lambda f: float(f(finite)) if len(finite) else None  # noqa: E731
    return {"pass_rate": 1.0 - len(failing) / n, "passed": n - len(failing),
            "max_error_p50_rad_s": stat(lambda e: np.percentile(e, 50)),
            "max_error_p95_rad_s": stat(lambda e: np.percentile(e, 95)),
            "max_error_mean_rad_s": stat(np.mean), "max_error_max_rad_s": stat(np.max),
            "failing_cases": failing}


def evaluate(client, base: PlantParams, cal: Calibration, n: int, seed: int,
             controllers=CONTROLLERS, options: SimOptions = SWEEP_OPTIONS) -> dict[str, list[dict]]:
    """A sweep's cases on the cluster, kept in memory (no store, no report): rows per
    controller in case order. The tuner scores its trials with it."""
    sizes = chunk_sizes(n)
    tasks = [ChunkTask(base, cal, seed, k, size, tuple(controllers), options) for k, size in enumerate(sizes)]
    token = fingerprint((cal, seed, n, time.time_ns()))
    rows: list[dict] = []
    cluster.run_tasks(client, run_chunk, tasks, [f"eval-{token}-chunk-{t.chunk}" for t in tasks],
                      lambda _task, result: rows.extend(result["rows"]))
    rows.sort(key=lambda r: r["case_index"])
    return {ctl: [r for r in rows if r["controller"] == ctl] for ctl in controllers}
