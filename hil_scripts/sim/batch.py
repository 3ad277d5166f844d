"""Batch path: N parameter variants through the closed-loop driver (hil_scripts.sim.closed_loop,
the compiled plant and TCU logic, the same code as the 1 ms loop), summarized per variant.
Used by robustness sweeps; `tcu-hil sim --batch N` reports shifts/s."""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass

import numpy as np

from dbc.node.hardening import cpus
from plant_emulator import PlantParams
from tcu.calibration import Calibration

from hil_scripts.sim.closed_loop import SAMPLE_S, SimOptions, run_cases
from hil_scripts.results.metrics import summarize

# Cases per call of the compiled driver: bounds the memory of the records (a case's three
# records are ~2 MB: the driver records in float64) while giving each thread enough cases to balance. The sweep
# sends chunks of this size as its tasks (hil_scripts.envelope.cases), one call each.
CHUNK_CASES = 50


def with_overrides(params: PlantParams, values: dict[str, float], name: str | None = None) -> PlantParams:
    """Copy of params with dotted keys replaced (``{"vehicle.mass_kg": 1800}``)."""
    sections: dict[str, dict] = {}
    for key, v in values.items():
        sec, field = key.split(".", 1)
        sections.setdefault(sec, {})[field] = v
    changes = {sec: dataclasses.replace(getattr(params, sec), **kv) for sec, kv in sections.items()}
    if name is not None:
        changes["name"] = name
    return dataclasses.replace(params, **changes)


@dataclass
class BatchResult:
    summaries: list[dict]
    wall_s: float
    simulated_s: float

    @property
    def shifts_per_s(self) -> float:
        done = sum(1 for s in self.summaries if s["shift_completed"])
        return done / self.wall_s if self.wall_s > 0 else float("nan")


def case_summary(res, windowed: bool) -> dict:
    """The run summary of one driver record (hil_scripts.results.metrics), as the sweep reads it."""
    rec = res.record
    s = summarize(rec)
    s["shift_completed"] = bool(s.get("shift_completed") and res.shift_completed and not res.truncated)
    if windowed and len(rec):  # the record starts shortly before the shift; the run at t = 0
        s["duration_s"] = float(rec["t_s"][-1])
    if res.truncated:
        s["record_truncated"] = True
    return s


def simulate_batch(params_list: list[PlantParams], cal: Calibration | list[Calibration], controller,
                   options: SimOptions = SimOptions(), dtype=np.float64, jobs: int | None = None) -> BatchResult:
    """Every variant under every controller (``controller``: one or a list; a list of
    calibrations: one per variant). Summaries ordered controller by controller. ``jobs``
    threads (default: one per CPU); results do not depend on it."""
    controllers = list(controller) if isinstance(controller, (list, tuple)) else [controller]
    set_threads(jobs)
    per_variant = isinstance(cal, (list, tuple))
    t0 = time.perf_counter()
    by_kind: list[list[dict]] = [[] for _ in controllers]
    simulated = 0.0
    for a in range(0, len(params_list), CHUNK_CASES):
        chunk = params_list[a:a + CHUNK_CASES]
        cals = cal[a:a + CHUNK_CASES] if per_variant else cal
        for row in run_cases(chunk, cals, controllers, options, dtype):
            for j, res in enumerate(row):
                by_kind[j].append(case_summary(res, options.record_pre_s is not None))
                if len(res.record):
                    simulated = max(simulated, float(res.record["t_s"][-1]) + SAMPLE_S)
    wall = time.perf_counter() - t0
    return BatchResult([s for kind in by_kind for s in kind], wall, simulated)


def default_jobs() -> int:
    """Threads for a batch: the CPUs this process may run on."""
    return max(1, len(cpus()) or os.cpu_count() or 1)


def set_threads(jobs: int | None) -> int:
    import numba
    n = min(default_jobs() if jobs is None else max(1, int(jobs)), numba.config.NUMBA_NUM_THREADS)
    numba.set_num_threads(n)
    return n
