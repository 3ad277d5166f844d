"""The driver model: follows a drive cycle's speed trace with the accelerator pedal and the
service brakes, as a test-bench robot driver does. Pure step logic, time passed in; the
plant process runs it as the rest of the vehicle (``CyclePlant``), every 10 ms, the period
of the DRIVER_Demand frame it fills.

The demand ``u`` is in percent of the engine's torque at the speed it runs (0: closed
throttle, 100: full load): a feed-forward of the trace (a road-load term over its speed and
an inertia term over its acceleration, read ``preview_s`` ahead, since the powertrain needs
time to answer), plus a PI on the speed error. A positive demand becomes the pedal through
the engine's part-load map turned around (``pedal_map``): the engine gives most of its torque
at small openings at low speed, and a driver who asks for a third of the torque presses the
pedal that gives it, as a bench's robot driver does once it has learnt the pedal map. A
negative demand beyond ``coast_band_pct`` (what the engine's drag gives by itself) is brake
pressure. At a standstill the trace asks for, the driver holds the car on the brake.
The integral only runs while the demand is not clipped (no wind-up at full pedal), and pedal
and brake move at bounded rates, as a foot does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .cycle import DriveCycle
from .params import DriverModelParams
from .plant import Plant
from .core_layout import SELECTOR_D

__all__ = ["DriverModel", "CyclePlant", "DRIVER_PERIOD_S"]

DRIVER_PERIOD_S = 0.010  # DRIVER_Demand's period: the driver looks and acts this often


@dataclass
class DriverState:
    integral_kmh_s: float = 0.0
    pedal_pct: float = 0.0
    brake_bar: float = 0.0
    t_s: float | None = None


class DriverModel:
    def __init__(self, params: DriverModelParams, cycle: DriveCycle, pedal_map=None) -> None:
        """``pedal_map(torque_pct, engine_speed_rad_s) -> pedal %`` (default: the pedal is the
        torque fraction)."""
        self.p, self.cycle = params, cycle
        self.pedal_map = pedal_map or (lambda u, w: u)
        self.s = DriverState(brake_bar=params.hold_brake_bar)

    def step(self, t_s: float, speed_kmh: float, engine_speed_rad_s: float = 0.0) -> tuple[float, float]:
        """(pedal %, brake bar) at t_s for the vehicle at speed_kmh."""
        p, s, c = self.p, self.s, self.cycle
        dt = DRIVER_PERIOD_S if s.t_s is None else max(t_s - s.t_s, 0.0)
        s.t_s = t_s
        v_ref = c.speed_kmh_at(t_s)
        a_ref = (c.speed_kmh_at(t_s + p.preview_s) - v_ref) / (3.6 * p.preview_s)  # m/s^2
        err = v_ref - speed_kmh
        if v_ref <= p.standstill_kmh:  # the trace stands: hold the car on the brake
            s.integral_kmh_s = 0.0
            pedal, brake = 0.0, p.hold_brake_bar
        else:
            u = (p.ff_speed_pct_per_kmh * v_ref + p.ff_accel_pct_per_m_s2 * a_ref + p.kp_pct_per_kmh * err
                 + p.ki_pct_per_kmh_s * s.integral_kmh_s)
            pedal = self.pedal_map(min(max(u, 0.0), 100.0), engine_speed_rad_s)
            brake = min(max((-u - p.coast_band_pct) * p.brake_bar_per_pct, 0.0), p.brake_max_bar)
            clipped = (u >= 100.0 and err > 0.0) or (brake >= p.brake_max_bar and err < 0.0)
            if not clipped:
                s.integral_kmh_s += err * dt
        s.pedal_pct = _toward(s.pedal_pct, pedal, p.pedal_rate_pct_per_s * dt)
        s.brake_bar = _toward(s.brake_bar, brake, p.brake_rate_bar_per_s * dt)
        return s.pedal_pct, s.brake_bar


def part_load_pedal(engine):
    """The pedal (%) at which the engine gives ``torque_pct`` of its full-load torque (above
    its drag) at a speed: the part-load map of plant_emulator.params.EngineParams turned
    around, phi = (1 - exp(-x / xc)) / (1 - exp(-1 / xc)), xc = shape * w / w_ref."""
    rpm = math.pi / 30.0
    xc_per_w, w_min = engine.part_load_shape / (engine.part_load_ref_rpm * rpm), 0.5 * engine.idle_speed_rpm * rpm

    def pedal(torque_pct: float, w: float) -> float:
        xc = xc_per_w * max(w, w_min)
        phi = min(max(torque_pct / 100.0, 0.0), 1.0)
        return min(100.0, -100.0 * xc * math.log(1.0 - phi * (1.0 - math.exp(-1.0 / xc))))
    return pedal


def _toward(x: float, target: float, step: float) -> float:
    return min(target, x + step) if target > x else max(target, x - step)


class CyclePlant(Plant):
    """The plant driven along a drive cycle: before each step that reaches a 10 ms boundary
    of its time the driver model looks at the vehicle's speed and sets pedal, brake, selector
    (D) and the cycle's grade. Everything else is the plant's (the same step_raw, outputs)."""

    def __init__(self, params, cycle: DriveCycle) -> None:
        super().__init__(params)
        self.cycle = cycle
        self.driver = DriverModel(params.driver_model, cycle, part_load_pedal(params.engine))
        self._next_look = 0  # the next 10 ms boundary, counted in driver periods
        self._look()

    def _look(self) -> None:
        t = self._next_look * DRIVER_PERIOD_S
        s = self.arrays.s[0]
        pedal, brake = self.driver.step(t, float(s["v"]) * 3.6, float(s["we"]))
        self.set_inputs(pedal, brake, SELECTOR_D, self.cycle.grade_deg_at(t))
        self._next_look += 1

    def step_raw(self, ia: float, ib: float, dt_s: float = 1e-3):
        y = super().step_raw(ia, ib, dt_s)
        if self.t_s >= self._next_look * DRIVER_PERIOD_S - 1e-9:
            while self._next_look * DRIVER_PERIOD_S < self.t_s - 1e-9:  # a step over several periods
                self._next_look += 1
            self._look()
        return y
