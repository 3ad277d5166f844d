"""Batch path: N parameter variants of the plant stepped at once as numpy arrays
(``BatchPlant``), each closed by its own TCU logic instance — the same controller code as
the 1 ms loop. Used for robustness sweeps; `tcu-hil sim --batch N` reports shifts/s."""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import numpy as np

from plant_emulator import BatchPlant, PlantParams, load_scenario
from tcu.calibration import Calibration
from tcu.logic import TcuInputs, TcuLogic
from tcu.phases import ControllerKind, ShiftPhase

from .metrics import summarize
from .offline import BUS_DELAY_SAMPLES, POWERTRAIN_PERIOD_SAMPLES, SAMPLE_S, SimOptions
from .record import RecordBuilder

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


def simulate_batch(params_list: list[PlantParams], cal: Calibration | list[Calibration], controller: ControllerKind | str,
                   options: SimOptions = SimOptions(), *, record: bool = True) -> BatchResult:
    """N variants at once; ``cal`` may be one calibration or one per variant (gain sweeps)."""
    n = len(params_list)
    cals = list(cal) if isinstance(cal, (list, tuple)) else [cal] * n
    if len(cals) != n:
        raise ValueError(f"simulate_batch: {n} plant variants but {len(cals)} calibrations")
    plant = BatchPlant(params_list)
    tcus = [TcuLogic(c, controller) for c in cals]
    recs = [RecordBuilder() for _ in range(n)] if record else None
    delay = options.bus_delay_samples
    pend_a = [np.array([c.shift.hold_a_current_a for c in cals])] * delay
    pend_b = [np.zeros(n)] * delay
    y = plant.outputs()
    held = None
    done_at = np.full(n, -1)
    n_max = int(round(options.max_duration_s / SAMPLE_S))
    t_wall = time.perf_counter()
    k = 0
    for k in range(n_max + 1):
        t = k * SAMPLE_S
        if k % POWERTRAIN_PERIOD_SAMPLES == 0:
            held = (y.output_speed_rad_s.tolist(), y.throttle_pct.tolist(), y.engine_torque_nm.tolist())
        wt, sl, we, pb = (y.turbine_speed_rad_s.tolist(), y.clutch_b_slip_rad_s.tolist(),
                          y.engine_speed_rad_s.tolist(), y.pressure_b_kpa.tolist())
        ua = np.empty(n)
        ub = np.empty(n)
        for i, tcu in enumerate(tcus):
            out = tcu.step(TcuInputs(t, wt[i], sl[i], we[i], held[0][i], held[1][i], held[2][i], pb[i]))
            ua[i], ub[i] = out.valve_a_current_a, out.valve_b_current_a
            if recs is not None:
                _append_row(recs[i], t, y, i, out)
            if done_at[i] < 0 and out.current_gear == 2 and out.shift_phase is ShiftPhase.IDLE:
                done_at[i] = k
        if (done_at >= 0).all() and k - done_at.max() >= options.after_shift_s / SAMPLE_S:
            break
        pend_a.append(ua)
        pend_b.append(ub)
        y = plant.step(pend_a.pop(0), pend_b.pop(0), SAMPLE_S)
    wall = time.perf_counter() - t_wall
    summaries = []
    for i in range(n):
        meta = {"scenario": params_list[i].name, "controller": tcus[i].kind.label, "mode": "offline-batch"}
        if recs is not None:
            s = summarize(recs[i].build(meta))
        else:
            s = dict(meta)
        s["shift_completed"] = bool(s.get("shift_completed") and done_at[i] >= 0)
        summaries.append(s)
    return BatchResult(summaries, wall, (k + 1) * SAMPLE_S)


def _append_row(rec: RecordBuilder, t, y, i, out):
    rec.append(
        t_s=t, throttle_pct=y.throttle_pct[i], engine_speed_rad_s=y.engine_speed_rad_s[i],
        engine_torque_nm=y.engine_torque_nm[i], turbine_speed_rad_s=y.turbine_speed_rad_s[i],
        output_speed_rad_s=y.output_speed_rad_s[i], slip_rad_s=y.clutch_b_slip_rad_s[i],
        pressure_a_kpa=y.pressure_a_kpa[i], pressure_b_kpa=y.pressure_b_kpa[i],
        valve_a_current_a=out.valve_a_current_a, valve_b_current_a=out.valve_b_current_a,
        phase=int(out.shift_phase), gear=out.current_gear, target_gear=out.target_gear,
        slip_ref_rad_s=out.slip_ref_rad_s, slip_error_rad_s=out.slip_error_rad_s,
        pressure_b_est_kpa=out.pressure_b_est_kpa, pressure_b_des_kpa=out.pressure_b_des_kpa,
        integral_state=out.integral_state, output_torque_nm=y.output_torque_nm[i],
        vehicle_accel_m_s2=y.vehicle_accel_m_s2[i], vehicle_speed_m_s=y.vehicle_speed_m_s[i],
        clutch_b_power_w=y.clutch_b_power_w[i])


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
