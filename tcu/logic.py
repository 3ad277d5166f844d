"""The TCU logic: shift sequencer around the paper's inertia-phase slip controller.

Pure and deterministic: ``TcuLogic.step(inputs) -> TcuOutputs`` once per sample, the
sample time passed in with the inputs. No clock, no bus, no files; the same object runs in
the 1 ms process, the offline simulation and trace replay.

Sequence of the power-on 1->2 upshift:
  IDLE(1st) --shift map--> FILL --fill_s--> TORQUE --torque_phase_s--> INERTIA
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
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from .calibration import Calibration
from .design_model import DesignModel
from .observer import PressureObserver
from .phases import ControllerKind, ShiftPhase
from .reference import SlipReference
from .slip_controller import SlipController
from .tables import Table1D

_SLIP_RATE_WINDOW = 10  # samples for the slip-rate estimate at the inertia-phase start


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


class TcuLogic:
    def __init__(self, cal: Calibration, controller: ControllerKind | str = ControllerKind.OFB_INT):
        self.cal = cal
        self.kind = ControllerKind.parse(controller) if isinstance(controller, str) else controller
        self.model = DesignModel.from_calibration(cal)
        m, sc, v = self.model, cal.slip_controller, cal.valve
        self.T = cal.timing.sample_s
        self.observer = PressureObserver(m, cal.observer.l1, cal.observer.l2, self.T)
        self.reference = SlipReference(cal.reference.duration_s)
        self.slip_ctl = SlipController(
            a1=m.a1, a2_per_s=m.a22_per_s, b22=m.b2_kpa_per_a_s, kappa1_per_s=sc.kappa1_per_s,
            kappa2_per_s=sc.kappa2_per_s, h_per_s2=sc.h_per_s2, tau2_s=sc.tau2_s, sample_s=self.T,
            u_min_a=v.current_min_a, u_max_a=v.current_max_a, x2_max_kpa=min(sc.pressure_des_max_kpa, v.line_pressure_kpa),
            integral=self.kind is ControllerKind.OFB_INT)
        self.upshift_line = Table1D(cal.shift.upshift_throttle_pct, cal.shift.upshift_speed_kmh, "upshift_speed_kmh")
        self.mu_a_static = cal.brake_a.mu_static
        self.gear = 1
        self.target_gear = 1
        self.phase = ShiftPhase.IDLE
        self.phase_t0 = 0.0
        self.shift_aborted = False
        self._u_a = cal.shift.hold_a_current_a
        self._u_b = 0.0
        # B currents commanded at the last ticks; [-1] is the newest (for the bus delay).
        self._u_b_hist = deque([0.0] * (cal.timing.actuation_delay_samples + 1),
                               maxlen=cal.timing.actuation_delay_samples + 1)
        self._slip_hist = deque(maxlen=_SLIP_RATE_WINDOW + 1)
        self._delay = cal.timing.actuation_delay_samples
        self._valve_phi = math.exp(-self.T / cal.valve.tau_cv_s)
        self._lock_count = 0
        self._ramp_from_a = 0.0
        self._ref = (0.0, 0.0)
        self._last_t = None

    # --- helpers ------------------------------------------------------------------------
    def _current_for_kpa(self, p_kpa: float) -> float:
        v = self.cal.valve
        return min(max(p_kpa / v.gain_kpa_per_a, v.current_min_a), v.current_max_a)

    def _b_pressure_for_torque(self, torque_nm: float, mu: float) -> float:
        cb = self.cal.clutch_b
        return cb.kiss_pressure_kpa + max(torque_nm, 0.0) / cb.torque_per_kpa_nm(mu)

    def _a_pressure_for_torque(self, torque_nm: float) -> float:
        ca = self.cal.brake_a
        return ca.kiss_pressure_kpa + max(torque_nm, 0.0) / ca.torque_per_kpa_nm(self.mu_a_static)

    def _enter(self, phase: ShiftPhase, t: float):
        self.phase = phase
        self.phase_t0 = t

    # --- one sample ---------------------------------------------------------------------
    def step(self, inp: TcuInputs) -> TcuOutputs:
        cal, m, t = self.cal, self.model, inp.t_s
        sh = cal.shift
        x1 = inp.clutch_b_slip_rad_s
        mu = m.mu_of_slip(x1)
        tt = m.turbine_torque_nm(inp.engine_speed_rad_s, inp.turbine_speed_rad_s)
        tl = m.load_torque_nm(inp.output_speed_rad_s)
        self._slip_hist.append(x1)

        # Observer first: it advances to this sample with the current that acted over the
        # last one (our command from delay+1 ticks ago).
        z_hat = self.observer.update(inp.turbine_speed_rad_s, x1, mu, tt, tl, self._u_b_hist[0])

        if not inp.speeds_valid:
            self._on_speed_fault(t)
        elif self.phase in (ShiftPhase.FAULT, ShiftPhase.ABORT_RETURN):
            self._enter(ShiftPhase.IDLE, t)  # valid frames are back
        elif self.phase is ShiftPhase.ABORT_RAMP and self.gear == 2:
            self._enter(ShiftPhase.IDLE, t)

        s = t - self.phase_t0
        ref, ref_dot = 0.0, 0.0
        x2d = 0.0
        u_a, u_b = self._u_a, self._u_b

        if self.phase is ShiftPhase.IDLE:
            if self.gear == 1:
                u_a, u_b = sh.hold_a_current_a, 0.0
                v_kmh = inp.output_speed_rad_s / m.final_drive_ratio * m.wheel_radius_m * 3.6
                if inp.speeds_valid and v_kmh >= self.upshift_line(inp.throttle_pct):
                    self.target_gear = 2
                    self.shift_aborted = False
                    self._enter(ShiftPhase.FILL, t)
                    s = 0.0
            else:
                u_a, u_b = 0.0, cal.valve.current_max_a

        if self.phase in (ShiftPhase.FILL, ShiftPhase.TORQUE):
            tt_ho = self._handover_torque(inp, tt)
        if self.phase is ShiftPhase.FILL:
            u_a = self._current_for_kpa(self._a_pressure_for_torque(sh.a_release_margin * tt_ho / cal.design_model.gamma))
            if s < sh.fast_fill_s:
                u_b = sh.fast_fill_current_a
            else:
                u_b = self._current_for_kpa(cal.clutch_b.kiss_pressure_kpa + sh.fill_hold_margin_kpa)
            if s >= sh.fill_s:
                self._enter(ShiftPhase.TORQUE, t)
                s = 0.0

        if self.phase is ShiftPhase.TORQUE:
            r = min(s / sh.torque_phase_s, 1.0)
            tb = r * sh.b_torque_overlap * tt_ho
            u_b = self._current_for_kpa(max(self._b_pressure_for_torque(tb, mu),
                                            cal.clutch_b.kiss_pressure_kpa + sh.fill_hold_margin_kpa))
            ta = sh.a_release_margin * max(tt_ho - tb, 0.0) / cal.design_model.gamma
            u_a = self._current_for_kpa(self._a_pressure_for_torque(ta)) if r < 1.0 else 0.0
            if r >= 1.0:
                self._start_inertia(t, x1, z_hat)
                s = 0.0

        if self.phase is ShiftPhase.INERTIA:
            u_a = 0.0
            ref, ref_dot, _ = self.reference.evaluate(s)
            f1, f2 = m.f1_f2(x1, mu, tt, tl)
            x2 = inp.pressure_b_kpa if self.kind is ControllerKind.SF else z_hat
            if x2 is None:
                raise ValueError("controller sf needs the true clutch-B pressure (PLANT_Truth.PressureB), got none")
            x1c, x2c, ref_c, ref_dot_c = x1, x2, ref, ref_dot
            if cal.slip_controller.predict_bus_delay and self._delay:
                x1c, x2c = self._predict(x1, x2, mu, f2)
                ref_c, ref_dot_c, _ = self.reference.evaluate(s + self._delay * self.T)
            u_b = self.slip_ctl.step(x1c, ref_c, ref_dot_c, mu, f2, x2c)
            x2d = self.slip_ctl.terms.x2d_kpa
            self._lock_count = self._lock_count + 1 if inp.clutch_b_slip_rad_s <= sh.lockup_slip_rad_s else 0
            if self._lock_count >= 3 or s >= cal.reference.duration_s + sh.inertia_overrun_s:
                self.slip_ctl.freeze_integral()
                self.observer.reset(z_hat)  # locked: the slip model no longer holds; valve model from here
                self._ramp_from_a = u_b
                self.gear = 2
                self._enter(ShiftPhase.LOCKUP, t)
                s = 0.0

        if self.phase is ShiftPhase.LOCKUP or self.phase is ShiftPhase.ABORT_RAMP:
            u_a = 0.0
            r = min(s / sh.lockup_ramp_s, 1.0) if self.phase is ShiftPhase.LOCKUP else min(s / (3 * sh.lockup_ramp_s), 1.0)
            u_b = self._ramp_from_a + r * (cal.valve.current_max_a - self._ramp_from_a)
            if r >= 1.0:
                self.gear = 2
                if self.phase is ShiftPhase.LOCKUP:
                    self._enter(ShiftPhase.IDLE, t)
                elif inp.speeds_valid:
                    self._enter(ShiftPhase.IDLE, t)
                else:
                    self._enter(ShiftPhase.FAULT, t)

        if self.phase is ShiftPhase.ABORT_RETURN:
            u_a, u_b = sh.hold_a_current_a, 0.0
        if self.phase is ShiftPhase.FAULT:
            u_a, u_b = (sh.hold_a_current_a, 0.0) if self.gear == 1 else (0.0, cal.valve.current_max_a)
        if self.phase is ShiftPhase.IDLE:
            self.target_gear = self.gear

        self._u_a, self._u_b = u_a, u_b
        self._u_b_hist.append(u_b)
        in_inertia = self.phase is ShiftPhase.INERTIA
        terms = self.slip_ctl.terms
        return TcuOutputs(
            valve_a_current_a=u_a, valve_b_current_a=u_b, current_gear=self.gear, target_gear=self.target_gear,
            shift_phase=self.phase, slip_ref_rad_s=ref if in_inertia else 0.0,
            slip_error_rad_s=(x1 - ref) if in_inertia else 0.0, pressure_b_est_kpa=z_hat,
            pressure_b_des_kpa=x2d if in_inertia else 0.0, integral_state=terms.chi if in_inertia else 0.0,
            fault_speed=not inp.speeds_valid, shift_inhibit=self.phase in (ShiftPhase.FAULT, ShiftPhase.ABORT_RETURN),
            shift_aborted=self.shift_aborted)

    def _handover_torque(self, inp: TcuInputs, tt_tables: float) -> float:
        """Turbine torque for the A-to-B hand-over (see ShiftCal.handover_uses_engine_torque)."""
        if not self.cal.shift.handover_uses_engine_torque:
            return tt_tables
        we = max(inp.engine_speed_rad_s, 1.0)
        sr = min(max(inp.turbine_speed_rad_s / we, 0.0), 1.0)
        return self.model.torque_ratio(sr) * max(inp.engine_torque_nm, 0.0)

    def _predict(self, x1, x2, mu, f2):
        """Slip and pressure when the command computed now starts to act: the commands
        already in flight drive the nominal valve model, the slip follows eq. (7a)."""
        m, T = self.model, self.T
        phi = self._valve_phi
        p, x1p = x2, x1
        for u in list(self._u_b_hist)[-self._delay:]:
            p_next = phi * p + (1.0 - phi) * self.cal.valve.gain_kpa_per_a * u
            x1p += T * (m.a1 * mu * 0.5 * (p + p_next) + f2)
            p = p_next
        return x1p, p

    def _start_inertia(self, t: float, x1: float, z_hat: float):
        hist = self._slip_hist
        v0 = (hist[-1] - hist[0]) / ((len(hist) - 1) * self.T) if len(hist) > 1 else 0.0
        self.reference.start(x1, v0)
        self.slip_ctl.reset()  # integral reset at the inertia-phase start
        self.observer.engage()
        self._lock_count = 0
        self._enter(ShiftPhase.INERTIA, t)

    def _on_speed_fault(self, t: float):
        if self.phase in (ShiftPhase.FILL, ShiftPhase.TORQUE):
            self.shift_aborted = True
            self.target_gear = 1
            self.observer.reset(self.observer.z_hat_kpa)
            self._enter(ShiftPhase.ABORT_RETURN, t)
        elif self.phase in (ShiftPhase.INERTIA, ShiftPhase.LOCKUP):
            self.shift_aborted = self.phase is ShiftPhase.INERTIA
            self._ramp_from_a = self._u_b
            self._enter(ShiftPhase.ABORT_RAMP, t)
        elif self.phase is ShiftPhase.IDLE:
            self._enter(ShiftPhase.FAULT, t)
