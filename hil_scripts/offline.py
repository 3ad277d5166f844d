"""Offline closed loop: plant and TCU logic in one process, no CAN, but with what the bus
will impose — the controller sees samples every 1 ms, 10 ms frames held between updates,
and its command acts one sample late (the plant applies the command of the previous
tick, as it will when the command frame arrives over the bus)."""
from __future__ import annotations

from dataclasses import dataclass

from plant_emulator import Plant, PlantParams, ValveCommand
from tcu.calibration import Calibration
from tcu.logic import TcuInputs, TcuLogic
from tcu.phases import ControllerKind, ShiftPhase

from .record import RecordBuilder, RunRecord

SAMPLE_S = 0.001
POWERTRAIN_PERIOD_SAMPLES = 10  # PLANT_Powertrain is a 10 ms frame
BUS_DELAY_SAMPLES = 1


@dataclass(frozen=True)
class SimOptions:
    max_duration_s: float = 12.0
    after_shift_s: float = 0.6  # keep simulating after lock-up, for jerk and oscillation
    bus_delay_samples: int = BUS_DELAY_SAMPLES


class _Held:
    """Sample-and-hold of the 10 ms powertrain frame's signals."""

    def __init__(self):
        self.output_speed = self.throttle = self.engine_torque = 0.0

    def update(self, k, y):
        if k % POWERTRAIN_PERIOD_SAMPLES == 0:
            self.output_speed = y.output_speed_rad_s
            self.throttle = y.throttle_pct
            self.engine_torque = y.engine_torque_nm


def tcu_inputs(t_s, y, held: _Held) -> TcuInputs:
    return TcuInputs(
        t_s=t_s, turbine_speed_rad_s=y.turbine_speed_rad_s, clutch_b_slip_rad_s=y.clutch_b_slip_rad_s,
        engine_speed_rad_s=y.engine_speed_rad_s, output_speed_rad_s=held.output_speed,
        throttle_pct=held.throttle, engine_torque_nm=held.engine_torque, pressure_b_kpa=y.pressure_b_kpa)


def simulate(params: PlantParams, cal: Calibration, controller: ControllerKind | str,
             options: SimOptions = SimOptions()) -> RunRecord:
    plant = Plant(params)
    tcu = TcuLogic(cal, controller)
    held = _Held()
    rec = RecordBuilder()
    pending = [ValveCommand(cal.shift.hold_a_current_a, 0.0)] * options.bus_delay_samples
    y = plant.outputs()
    n_max = int(round(options.max_duration_s / SAMPLE_S))
    done_at = None
    for k in range(n_max + 1):
        t = k * SAMPLE_S
        held.update(k, y)
        out = tcu.step(tcu_inputs(t, y, held))
        _append(rec, t, y, out)
        if done_at is None and out.current_gear == 2 and out.shift_phase is ShiftPhase.IDLE:
            done_at = k
        if done_at is not None and k - done_at >= options.after_shift_s / SAMPLE_S:
            break
        cmd = ValveCommand(out.valve_a_current_a, out.valve_b_current_a)
        pending.append(cmd)
        y = plant.step(pending.pop(0), SAMPLE_S)
    return rec.build(meta={"scenario": params.name, "controller": tcu.kind.label, "mode": "offline",
                           "shift_completed": done_at is not None, "calibration": cal.source})


def _append(rec: RecordBuilder, t, y, out):
    rec.append(
        t_s=t, throttle_pct=y.throttle_pct, engine_speed_rad_s=y.engine_speed_rad_s, engine_torque_nm=y.engine_torque_nm,
        turbine_speed_rad_s=y.turbine_speed_rad_s, output_speed_rad_s=y.output_speed_rad_s,
        slip_rad_s=y.clutch_b_slip_rad_s, pressure_a_kpa=y.pressure_a_kpa, pressure_b_kpa=y.pressure_b_kpa,
        valve_a_current_a=out.valve_a_current_a, valve_b_current_a=out.valve_b_current_a, phase=int(out.shift_phase),
        gear=out.current_gear, target_gear=out.target_gear, slip_ref_rad_s=out.slip_ref_rad_s,
        slip_error_rad_s=out.slip_error_rad_s, pressure_b_est_kpa=out.pressure_b_est_kpa,
        pressure_b_des_kpa=out.pressure_b_des_kpa, integral_state=out.integral_state,
        output_torque_nm=y.output_torque_nm, vehicle_accel_m_s2=y.vehicle_accel_m_s2,
        vehicle_speed_m_s=y.vehicle_speed_m_s, clutch_b_power_w=y.clutch_b_power_w)
