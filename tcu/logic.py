"""The TCU logic: shift sequencer around the paper's inertia-phase slip controller.

Pure and deterministic: ``TcuLogic.step(inputs) -> TcuOutputs`` once per sample, the
sample time passed in with the inputs. No clock, no bus, no files; the same object runs in
the 1 ms process, the offline simulation and trace replay. The work is done by the
compiled core (tcu.core); this class holds its arrays and converts to and from the
dataclasses below.

The shift schedule (tcu/shift_schedule.py: the up and down lines, the guards, kickdown) asks
for a gear every sample; the one sequence so far is the 1->2 upshift, started when it asks for
2nd in 1st (a 2->1 it asks for shows in TCU_Status and waits for its own sequence):
  IDLE(1st) --schedule asks 2nd--> FILL --fill_s--> TORQUE --torque_phase_s--> INERTIA
  --|slip| < lockup_slip--> LOCKUP --lockup_ramp_s--> IDLE(2nd)
In FILL clutch B is fast-filled then held just above its kiss point while brake A is
lowered to a margin above the torque it must react. In TORQUE clutch B's torque is
ramped up to the turbine torque while brake A's capacity follows the reaction torque
that remains, (T_t - T_B)/gamma, kept `a_release_margin` above it, so A lets go exactly when
B has taken the torque over: no flare, no tie-up. In INERTIA the selected controller
tracks the no-lurch reference down to lock-up.

Sensor faults (``speeds_valid`` false: missing/invalid speed frames for the timeout):
  outside a shift -> FAULT: hold the gear, inhibit shifts, until valid frames return;
  in FILL/TORQUE -> ABORT_RETURN: clutch B dumped, brake A re-applied (back to 1st);
  in INERTIA/LOCKUP -> ABORT_RAMP: clutch B ramped open loop to full, finishing the
  engagement (the speeds needed for closed loop are gone, and going back to 1st from
  mid-inertia would mean a second uncontrolled slip event).

``TcuLogic(cal, kind)`` is one TCU (scalars in, scalars out); ``TcuLogic(cal, kind, n=N)``
steps N variants at once (arrays of shape (N,) in and out), each in its own phase.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import core
from .calibration import Calibration
from .phases import ControllerKind, ShiftPhase
from .shift_schedule import ShiftSchedule


@dataclass(frozen=True)
class TcuInputs:
    t_s: float
    turbine_speed_rad_s: float
    clutch_b_slip_rad_s: float
    engine_speed_rad_s: float
    output_speed_rad_s: float
    throttle_pct: float
    engine_torque_nm: float = 0.0
    pressure_b_kpa: float | None = None  # ground truth, used by the `sf` controller only
    speeds_valid: bool = True
    sample_age_s: float = 0.0  # how much older than t_s the speeds are (0: this sample's own)
    pedal_pct: float | None = None  # the driver's accelerator pedal (None: as throttle_pct)
    brake_bar: float = 0.0
    selector: int = 3  # DRIVER_Demand.Selector's value: 0 P, 1 R, 2 N, 3 D
    driver_valid: bool = True


@dataclass(frozen=True)
class TcuOutputs:
    valve_a_current_a: float
    valve_b_current_a: float
    current_gear: int
    target_gear: int
    shift_phase: ShiftPhase
    slip_ref_rad_s: float
    slip_error_rad_s: float
    pressure_b_est_kpa: float
    pressure_b_des_kpa: float
    integral_state: float
    fault_speed: bool
    shift_inhibit: bool
    shift_aborted: bool
    loop_gain_scale: float = 1.0  # the limit-cycle guard's kappa2 factor (1: not detuned)
    shift_type: int = 0  # tcu.phases.ShiftType
    shift_reason: int = 0  # tcu.phases.ShiftReason
    fault_driver: bool = False  # the driver's demand is invalid or missing: pedal 0, gear held
    requested_gear: int = 1  # the gear the shift schedule asks for


assert tuple(TcuInputs.__dataclass_fields__) == core.INPUT_FIELDS
assert tuple(TcuOutputs.__dataclass_fields__) == core.OUTPUT_FIELDS
_INT = frozenset(("current_gear", "target_gear", "shift_type", "shift_reason", "requested_gear"))
_BOOL = frozenset(("fault_speed", "shift_inhibit", "shift_aborted", "fault_driver"))


class TcuLogic:
    """The compiled logic for one TCU (``n=None``) or N variants. ``step(TcuInputs)`` is the
    convenient form; the 1 ms process fills ``inp`` itself and calls ``step_raw()``."""

    def __init__(self, cal: Calibration, controller: ControllerKind | str = ControllerKind.OFB_INT,
                 n: int | None = None, schedule: ShiftSchedule | None = None):
        self.cal = cal
        self.schedule = schedule
        self.kind = ControllerKind.parse(controller) if isinstance(controller, str) else controller
        self.n = n
        rows = 1 if n is None else n
        self.arrays = core.build([cal] * rows, [self.kind] * rows, None if schedule is None else [schedule] * rows)
        self.inp = np.zeros((rows, len(core.INPUT_FIELDS)))
        self.out = np.zeros((rows, len(core.OUTPUT_FIELDS)))

    # --- state (one TCU) ----------------------------------------------------------------
    @property
    def state(self):
        """The state record of the first (only) variant (tcu.core.STATE_DTYPE)."""
        return self.arrays.s[0]

    @property
    def phase(self) -> ShiftPhase:
        return ShiftPhase(int(self.arrays.s["phase"][0]))

    @phase.setter
    def phase(self, value: ShiftPhase) -> None:
        self.arrays.s["phase"][0] = int(value)

    @property
    def phase_t0(self) -> float:
        return float(self.arrays.s["phase_t0"][0])

    @phase_t0.setter
    def phase_t0(self, value: float) -> None:
        self.arrays.s["phase_t0"][0] = value

    # --- stepping -----------------------------------------------------------------------
    def step_raw(self) -> np.ndarray:
        """Step every variant on ``self.inp``; returns ``self.out`` (core.OUTPUT_FIELDS)."""
        core.step_all(*self.arrays, self.inp, self.out)
        return self.out

    def step(self, inp: TcuInputs) -> TcuOutputs:
        x = self.inp
        p = inp.pressure_b_kpa
        if self.n is None:
            x[0] = (inp.t_s, inp.turbine_speed_rad_s, inp.clutch_b_slip_rad_s, inp.engine_speed_rad_s,
                    inp.output_speed_rad_s, inp.throttle_pct, inp.engine_torque_nm,
                    np.nan if p is None else p, 1.0 if inp.speeds_valid else 0.0, inp.sample_age_s,
                    inp.throttle_pct if inp.pedal_pct is None else inp.pedal_pct, inp.brake_bar, inp.selector,
                    1.0 if inp.driver_valid else 0.0)
            o = self.step_raw()[0]
            return TcuOutputs(float(o[0]), float(o[1]), int(o[2]), int(o[3]), ShiftPhase(int(o[4])), float(o[5]),
                              float(o[6]), float(o[7]), float(o[8]), float(o[9]), bool(o[10]), bool(o[11]),
                              bool(o[12]), float(o[13]), int(o[14]), int(o[15]), bool(o[16]), int(o[17]))
        for j, name in enumerate(core.INPUT_FIELDS):
            v = getattr(inp, name)
            if name == "pedal_pct" and v is None:
                v = inp.throttle_pct
            x[:, j] = np.nan if v is None else np.asarray(v, dtype=float)
        o = self.step_raw()
        vals = {}
        for j, name in enumerate(core.OUTPUT_FIELDS):
            col = o[:, j]
            vals[name] = (col.astype(np.int64) if name in _INT or name == "shift_phase"
                          else col != 0.0 if name in _BOOL else col.copy())
        return TcuOutputs(**vals)
