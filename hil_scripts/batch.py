"""Batch path: N parameter variants stepped at once as numpy arrays — the plant
(``BatchPlant``) and the TCU logic (``TcuLogic(..., n=N)``), the same code as the 1 ms
loop. Used for robustness sweeps; `tcu-hil sim --batch N` reports shifts/s."""
from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from plant_emulator import BatchPlant, PlantParams, load_scenario
from tcu.calibration import Calibration
from tcu.logic import TcuInputs, TcuLogic
from tcu.phases import ControllerKind, ShiftPhase

from .metrics import summarize
from .offline import POWERTRAIN_PERIOD_SAMPLES, SAMPLE_S, SimOptions
from .record import RunRecord

# Robustness ranges for random variants: the DESIGN scenario keys between light and heavy,
# and the valve/clutch mismatch keys around their shipped values.
VARIANT_RANGES = {
    "engine.torque_scale": (0.85, 1.15),
    "torque_converter.capacity_scale": (0.85, 1.15),
    "vehicle.mass_kg": (1200.0, 2000.0),
    "road.grade_deg": (0.0, 5.0),
    "driveline.turbine_inertia_kg_m2": (0.03, 0.10),
    "valve_b.gain_scale": (1.0, 1.15),
    "valve_b.tau_s": (0.020, 0.030),
    "clutch_b.mu_scale": (0.90, 1.0),
}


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


def random_variants(base: PlantParams, n: int, seed: int) -> list[tuple[PlantParams, dict]]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        vals = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in VARIANT_RANGES.items()}
        out.append((with_overrides(base, vals, name=f"{base.name}-variant{i}"), vals))
    return out


@dataclass
class BatchResult:
    summaries: list[dict]
    wall_s: float
    simulated_s: float

    @property
    def shifts_per_s(self) -> float:
        done = sum(1 for s in self.summaries if s["shift_completed"])
        return done / self.wall_s if self.wall_s > 0 else float("nan")


# What the batch path records per variant: the columns metrics.summarize reads.
BATCH_COLUMNS = ("t_s", "phase", "gear", "slip_rad_s", "slip_ref_rad_s", "pressure_b_est_kpa", "pressure_b_kpa",
                 "vehicle_accel_m_s2", "clutch_b_power_w", "turbine_speed_rad_s", "output_torque_nm")


class _PerVariantLogic:
    """One scalar TcuLogic per variant (when each variant has its own calibration), with
    the vectorized logic's array interface."""

    def __init__(self, cals, controller, logics=None):
        self.logics = logics if logics is not None else [TcuLogic(c, controller) for c in cals]

    def select(self, keep):
        return _PerVariantLogic(None, None, [self.logics[i] for i in keep])

    def step(self, inp: TcuInputs):
        vals = [np.asarray(v, float) for v in (inp.turbine_speed_rad_s, inp.clutch_b_slip_rad_s, inp.engine_speed_rad_s,
                                                inp.output_speed_rad_s, inp.throttle_pct, inp.engine_torque_nm,
                                                inp.pressure_b_kpa)]
        outs = [lg.step(TcuInputs(inp.t_s, *(float(v[i]) for v in vals))) for i, lg in enumerate(self.logics)]
        return SimpleNamespace(**{f: np.array([getattr(o, f) for o in outs], dtype=float) for f in (
            "valve_a_current_a", "valve_b_current_a", "shift_phase", "current_gear", "slip_ref_rad_s",
            "pressure_b_est_kpa")})


# Drop finished variants from the batch once this share of those still stepping is done:
# the launch to the shift point takes 1.5-8 s across the envelope, and stepping the done
# ones until the slowest finishes was most of a sweep's time.
RETIRE_SHARE = 0.05


def simulate_batch(params_list: list[PlantParams], cal: Calibration | list[Calibration],
                   controller: ControllerKind | str | list, options: SimOptions = SimOptions(),
                   dtype=np.float64) -> BatchResult:
    """N plant variants at once. With one calibration the TCU logic is vectorized too
    (``TcuLogic(..., n=N)``: the same code as the 1 ms loop, on arrays); with one
    calibration per variant (gain sweeps) each variant gets its own scalar TcuLogic.
    ``controller`` may be a list: every variant then runs once per controller, all in one
    plant batch (summaries ordered controller by controller). Until its shift starts a
    variant is stepped once for all controllers (the launch in 1st gear does not depend on
    the controller); at the shift it is handed over to each (TcuLogic.gather).
    Each variant's record ends ``after_shift_s`` after its shift completed (or at
    ``max_duration_s``), as in the offline simulation; finished variants leave the batch."""
    controllers = list(controller) if isinstance(controller, (list, tuple)) else [controller]
    kinds = [ControllerKind.parse(c) if isinstance(c, str) else c for c in controllers]
    n1 = len(params_list)
    per_variant = isinstance(cal, (list, tuple))
    cals = list(cal) if per_variant else [cal] * n1
    if len(cals) != n1:
        raise ValueError(f"simulate_batch: {n1} plant variants but {len(cals)} calibrations")
    nc = len(kinds)
    n = n1 * nc
    # Rows of the batch, identified by record id: j * n1 + i for case i under controller j,
    # n + i for case i still launching (shared). Rows stay sorted by id, so each logic's
    # rows are one slice.
    shared = not per_variant and nc > 1
    if shared:
        rec = n + np.arange(n1)
        logics = [TcuLogic(cal, k, n=0) for k in kinds] + [TcuLogic(cal, kinds[-1], n=n1)]
    else:
        rec = np.arange(n)
        logics = [_PerVariantLogic(cals, k) if per_variant else TcuLogic(cal, k, n=n1) for k in kinds]
    plant = BatchPlant([params_list[i % n1] for i in rec])
    delay = options.bus_delay_samples
    pend_a = [np.array([cals[i % n1].shift.hold_a_current_a for i in rec])] * delay
    pend_b = [np.zeros(len(rec))] * delay
    y = plant.outputs()
    n_max = int(round(options.max_duration_s / SAMPLE_S))
    after = options.after_shift_s / SAMPLE_S
    segments, rows, seg_k0 = [], [], 0  # (first step, record ids, data[steps, columns, rows]) per stretch
    done_at = np.full(n, -1)
    end_at = np.full(n + n1, n_max)  # last recorded step of each record
    fork_at = np.full(n1, -1)  # last step of case i's shared launch record
    t_wall = time.perf_counter()
    k = 0
    for k in range(n_max + 1):
        t = k * SAMPLE_S
        if k % POWERTRAIN_PERIOD_SAMPLES == 0:  # the 10 ms frame's signals, held
            held = (y.output_speed_rad_s.copy(), y.throttle_pct.copy(), y.engine_torque_nm.copy())
        meas = (y.turbine_speed_rad_s, y.clutch_b_slip_rad_s, y.engine_speed_rad_s, *held, y.pressure_b_kpa)
        m = len(rec)
        ua, ub, phase, gear, ref, p_est = (np.empty(m) for _ in range(6))
        bounds = np.searchsorted(rec, np.arange(nc + 2) * n1)  # rows of each logic (controllers, launch)
        for j, logic in enumerate(logics):
            sl = slice(bounds[j], bounds[j + 1])
            if sl.start == sl.stop:
                continue
            out = logic.step(TcuInputs(t, *(v[sl] for v in meas)))
            ua[sl], ub[sl] = out.valve_a_current_a, out.valve_b_current_a
            phase[sl], gear[sl] = out.shift_phase, out.current_gear
            ref[sl], p_est[sl] = out.slip_ref_rad_s, out.pressure_b_est_kpa
        rows.append(np.array([np.full(m, t), phase, gear, y.clutch_b_slip_rad_s, ref, p_est, y.pressure_b_kpa,
                              y.vehicle_accel_m_s2, y.clutch_b_power_w, y.turbine_speed_rad_s, y.output_torque_nm],
                             dtype=dtype))
        own = rec < n  # rows with their own controller
        d = np.where(own, done_at[np.minimum(rec, n - 1)], 0)
        newly = own & (d < 0) & (gear == 2) & (phase == int(ShiftPhase.IDLE))
        done_at[rec[newly]] = k
        d = np.where(own, done_at[np.minimum(rec, n - 1)], -1)
        finished = own & (d >= 0) & (k - d >= after)
        end_at[rec[finished & (end_at[rec] > k)]] = k
        # Shift started: the controllers part from here. Fill and torque phase (0.27 s) do not
        # depend on the controller either, so hand-overs are gathered to every 10th step.
        forking = ~own & (phase != int(ShiftPhase.IDLE)) & (k % POWERTRAIN_PERIOD_SAMPLES == 0)
        if finished.all():
            break
        pend_a.append(ua.copy())
        pend_b.append(ub.copy())
        if forking.any() or finished.sum() >= max(1.0, RETIRE_SHARE * m):
            segments.append((seg_k0, rec, np.stack(rows)))
            rows, seg_k0 = [], k + 1
            cases = rec[forking] - n
            end_at[rec[forking]] = k
            fork_at[cases] = k
            keep = np.nonzero(~finished & ~forking)[0]
            src = np.concatenate([keep] + [np.nonzero(forking)[0]] * nc)
            new_rec = np.concatenate([rec[keep]] + [j * n1 + cases for j in range(nc)])
            order = np.argsort(new_rec, kind="stable")
            src, new_rec = src[order], new_rec[order]
            # each new logic: its rows from its own old logic or from the launch logic
            launch = len(logics) - 1 if shared else None
            new_logics = []
            for j, lg in enumerate(logics):
                mine = (new_rec >= j * n1) & (new_rec < (j + 1) * n1) if j < nc else new_rec >= n
                rows_j = src[mine]
                if j == launch or not shared:
                    new_logics.append(lg.select(rows_j - bounds[j]))
                else:  # rows of logic j, then of the launch logic, laid end to end
                    from_launch = rows_j >= bounds[launch]
                    idx = np.where(from_launch, rows_j - bounds[launch] + lg.n, rows_j - bounds[j])
                    new_logics.append(TcuLogic.gather(cal, kinds[j], [lg, logics[launch]], idx))
            logics = new_logics
            plant = plant.select(src)
            pend_a, pend_b = [x[src] for x in pend_a], [x[src] for x in pend_b]
            held = tuple(x[src] for x in held)
            rec = new_rec
        y = plant.step(pend_a.pop(0), pend_b.pop(0), SAMPLE_S)
    wall = time.perf_counter() - t_wall
    segments.append((seg_k0, rec, np.stack(rows)))
    del rows

    def piece(r, k_from, k_to):  # steps k_from..k_to of record r
        out = []
        for k0, sids, data in segments:
            lo, hi = max(k_from, k0), min(k_to, k0 + len(data) - 1)
            if lo > hi:
                continue
            col = np.searchsorted(sids, r)  # record ids stay sorted in every segment
            if col < len(sids) and sids[col] == r:
                out.append(data[lo - k0:hi - k0 + 1, :, col])
        return out

    summaries = []
    for j, kind in enumerate(kinds):
        for i in range(n1):
            v = j * n1 + i
            if not shared:
                parts = piece(v, 0, end_at[v])
            elif fork_at[i] < 0:  # never shifted: the launch is the whole run
                parts = piece(n + i, 0, end_at[n + i])
            else:
                parts = piece(n + i, 0, fork_at[i]) + piece(v, fork_at[i] + 1, end_at[v])
            col = np.concatenate(parts)
            r = RunRecord({c: col[:, ci].astype(np.float64) for ci, c in enumerate(BATCH_COLUMNS)},
                          {"scenario": params_list[i].name, "controller": kind.label, "mode": "offline-batch"})
            summ = summarize(r)
            summ["shift_completed"] = bool(summ.get("shift_completed") and done_at[v] >= 0)
            summaries.append(summ)
    return BatchResult(summaries, wall, (k + 1) * SAMPLE_S)


def default_jobs() -> int:
    """Worker processes for a batch: the CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def simulate_batch_parallel(params_list: list[PlantParams], cal: Calibration, controller: list,
                            options: SimOptions = SimOptions(), dtype=np.float64, jobs: int = 1) -> BatchResult:
    """simulate_batch split over ``jobs`` worker processes, each stepping its own share
    of the variants (all controllers). The variants are independent, so the summaries are
    the same as one batch gives, in the same order (controller by controller)."""
    controllers = list(controller) if isinstance(controller, (list, tuple)) else [controller]
    n1 = len(params_list)
    jobs = max(1, min(jobs, n1))
    if jobs == 1:
        return simulate_batch(params_list, cal, controllers, options, dtype)
    bounds = np.linspace(0, n1, jobs + 1).astype(int)
    chunks = [params_list[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    t0 = time.perf_counter()
    # spawn: workers start clean (no inherited bus sockets, locks or signal handlers)
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        parts = list(pool.map(simulate_batch, chunks, [cal] * jobs, [controllers] * jobs,
                              [options] * jobs, [dtype] * jobs))
    wall = time.perf_counter() - t0
    summaries = []
    for j in range(len(controllers)):
        for chunk, part in zip(chunks, parts):
            summaries += part.summaries[j * len(chunk):(j + 1) * len(chunk)]
    return BatchResult(summaries, wall, max(p.simulated_s for p in parts))


def run_batch_command(args, cal: Calibration, opts: SimOptions) -> int:
    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    base = load_scenario(args.scenario)
    variants = random_variants(base, args.batch, args.seed)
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
