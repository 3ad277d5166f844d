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

One implementation for one vehicle and for N: ``TcuLogic(cal, kind)`` steps floats (the
1 ms loop), ``TcuLogic(cal, kind, n=N)`` steps numpy arrays of N variants at once (batch
sweeps), every variant in its own phase. The sequencer is therefore written as masked
updates, block after block in the order of the phases, so a variant that changes phase
runs the next phase's block in the same sample, as a chain of ifs would.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from .calibration import Calibration
from .design_model import DesignModel
from .observer import PressureObserver
from .ops import ArrayOps, ScalarOps
from .phases import ControllerKind, ShiftPhase
from .reference import SlipReference
from .slip_controller import SlipControlTerms, SlipController
from .tables import Table1D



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
    loop_gain_scale: float = 1.0  # the limit-cycle guard's kappa2 factor (1: not detuned)


class TcuLogic:
    def __init__(self, cal: Calibration, controller: ControllerKind | str = ControllerKind.OFB_INT,
                 n: int | None = None):
        self.cal = cal
        self.kind = ControllerKind.parse(controller) if isinstance(controller, str) else controller
        self.n = n
        self.xp = ScalarOps if n is None else ArrayOps
        zero = 0.0 if n is None else np.zeros(n)
        izero = 0 if n is None else np.zeros(n, dtype=np.int64)
        self.model = DesignModel.from_calibration(cal)
        m, sc, v = self.model, cal.slip_controller, cal.valve
        self.T = cal.timing.sample_s
        self.observer = PressureObserver(m, cal.observer.l1, cal.observer.l2, self.T, zero)
        self.reference = SlipReference(cal.reference.duration_s, zero)
        self.slip_ctl = SlipController(
            a1=m.a1, a2_per_s=m.a22_per_s, b22=m.b2_kpa_per_a_s,
            kappa1_per_s=sc.kappa1_per_s if self.kind is ControllerKind.OFB_INT else sc.kappa1_without_integral_per_s,
            kappa2_per_s=sc.kappa2_per_s, h_per_s2=sc.h_per_s2, tau2_s=sc.tau2_s, sample_s=self.T,
            u_min_a=v.current_min_a, u_max_a=v.current_max_a, x2_max_kpa=min(sc.pressure_des_max_kpa, v.line_pressure_kpa),
            integral=self.kind is ControllerKind.OFB_INT, zero=zero)
        self.upshift_line = Table1D(cal.shift.upshift_throttle_pct, cal.shift.upshift_speed_kmh, "upshift_speed_kmh")
        self.mu_a_static = cal.brake_a.mu_static
        self.gear = izero + 1
        self.target_gear = izero + 1
        self.phase = izero + int(ShiftPhase.IDLE)
        self.phase_t0 = zero + 0.0
        self.shift_aborted = zero != zero
        self._u_a = zero + cal.shift.hold_a_current_a
        self._u_b = zero + 0.0
        # B currents commanded at the last ticks; [-1] is the newest (for the bus delay).
        self._delay = cal.timing.actuation_delay_samples
        self._u_b_hist = deque([zero + 0.0] * (self._delay + 1), maxlen=self._delay + 1)
        window = max(1, round(cal.reference.start_rate_window_s / self.T))  # samples for the start slip rate
        self._slip_hist = deque(maxlen=window + 1)
        self._valve_phi = math.exp(-self.T / cal.valve.tau_cv_s)
        self._lock_count = izero + 0
        self._ramp_from = zero + 0.0
        self._flare_int = zero + 0.0  # integral of the torque-phase flare [rad]
        # limit-cycle guard (SlipControllerCal.oscillation_*): high-pass state, envelope, gain scale
        self._osc_lp = zero + 0.0
        self._osc_lp2 = zero + 0.0
        self._osc_env = zero + 0.0
        self.gain_scale = zero + 1.0
        self._osc_a_hp = 1.0 - math.exp(-sc.oscillation_highpass_rad_s * self.T)
        self._osc_a_env = 1.0 - math.exp(-sc.oscillation_envelope_rad_s * self.T)

    def select(self, keep) -> "TcuLogic":
        """For N variants: the variants at indices ``keep``, in that order, with all their
        state (a batch drops the variants it has finished with)."""
        return TcuLogic.gather(self.cal, self.kind, [self], keep)

    @staticmethod
    def gather(cal: Calibration, kind: ControllerKind, sources: list["TcuLogic"], rows) -> "TcuLogic":
        """A logic for ``kind`` whose variants are ``rows`` of the sources' variants laid end
        to end, with all their state; constants are the new kind's own. Before the inertia
        phase the state does not depend on the kind, so one launch logic can hand each of
        its variants over to every controller when its shift starts."""
        rows = np.asarray(rows, dtype=np.int64)
        new = TcuLogic(cal, kind, n=len(rows))
        live = [s for s in sources if s.n]  # a logic with no variants was never stepped: nothing to carry
        if not live:
            return new
        ns = [s.n for s in live]
        if len(rows) and rows.max() >= sum(ns):
            raise IndexError(f"TcuLogic.gather: row {rows.max()} of {sum(ns)} variants")
        for attr in (None, "observer", "reference", "slip_ctl"):
            objs = [s if attr is None else getattr(s, attr) for s in live]
            dst = new if attr is None else getattr(new, attr)
            for name in vars(objs[0]):
                if name in ("n", "observer", "reference", "slip_ctl"):
                    continue
                v = _stack_rows([vars(o)[name] for o in objs], rows, ns)
                if v is not _SHARED:
                    setattr(dst, name, v)
        return new

    # --- helpers ------------------------------------------------------------------------
    def _current_for_kpa(self, p_kpa):
        v = self.cal.valve
        return self.xp.clip(p_kpa / v.gain_kpa_per_a, v.current_min_a, v.current_max_a)

    def _b_pressure_for_torque(self, torque_nm, mu):
        cb = self.cal.clutch_b
        return cb.kiss_pressure_kpa + self.xp.maximum(torque_nm, 0.0) / cb.torque_per_kpa_nm(mu)

    def _a_pressure_for_torque(self, torque_nm):
        ca = self.cal.brake_a
        return ca.kiss_pressure_kpa + self.xp.maximum(torque_nm, 0.0) / ca.torque_per_kpa_nm(self.mu_a_static)

    def _is(self, phase: ShiftPhase):
        return self.phase == int(phase)

    def _enter(self, where, phase: ShiftPhase, t: float):
        self.phase = self.xp.where(where, int(phase), self.phase)
        self.phase_t0 = self.xp.where(where, t, self.phase_t0)

    # --- one sample ---------------------------------------------------------------------
    def step(self, inp: TcuInputs) -> TcuOutputs:
        cal, m, t, xp = self.cal, self.model, inp.t_s, self.xp
        sh = cal.shift
        AND, OR, NOT, W = xp.logical_and, xp.logical_or, xp.logical_not, xp.where
        x1 = inp.clutch_b_slip_rad_s
        mu = m.mu_of_slip(x1)
        tt = m.turbine_torque_nm(inp.engine_speed_rad_s, inp.turbine_speed_rad_s)
        tl = m.load_torque_nm(inp.output_speed_rad_s)
        if cal.reference.start_rate_without_flare:  # the slip with brake A's backward turning taken out
            self._slip_hist.append(xp.minimum(x1, inp.turbine_speed_rad_s / (1.0 + cal.design_model.gamma)))
        else:
            self._slip_hist.append(x1)

        # Observer first: it advances to this sample with the current that acted over the
        # last one (our command from delay+1 ticks ago).
        z_hat = self.observer.update(inp.turbine_speed_rad_s, x1, mu, tt, tl, self._u_b_hist[0])

        # Sensor faults and recovery, before the sequence.
        valid = inp.speeds_valid if self.n is None else np.broadcast_to(np.asarray(inp.speeds_valid, bool), (self.n,))
        invalid = NOT(valid)
        in_fill_torque = OR(self._is(ShiftPhase.FILL), self._is(ShiftPhase.TORQUE))
        in_inertia_lock = OR(self._is(ShiftPhase.INERTIA), self._is(ShiftPhase.LOCKUP))
        to_return = AND(invalid, in_fill_torque)
        to_ramp = AND(invalid, in_inertia_lock)
        to_fault = AND(invalid, self._is(ShiftPhase.IDLE))
        recover = AND(valid, OR(OR(self._is(ShiftPhase.FAULT), self._is(ShiftPhase.ABORT_RETURN)),
                                AND(self._is(ShiftPhase.ABORT_RAMP), self.gear == 2)))
        self.shift_aborted = W(to_return, True, W(to_ramp, self._is(ShiftPhase.INERTIA), self.shift_aborted))
        self.target_gear = W(to_return, 1, self.target_gear)
        self.observer.reset(self.observer.z_hat_kpa, where=to_return)
        self._ramp_from = W(to_ramp, self._u_b, self._ramp_from)
        self._enter(to_return, ShiftPhase.ABORT_RETURN, t)
        self._enter(to_ramp, ShiftPhase.ABORT_RAMP, t)
        self._enter(to_fault, ShiftPhase.FAULT, t)
        self._enter(recover, ShiftPhase.IDLE, t)

        s = t - self.phase_t0
        ref = ref_dot = x2d = 0.0 * x1
        u_a, u_b = self._u_a, self._u_b

        # IDLE: hold the gear; in 1st, the shift map starts the upshift.
        here = self._is(ShiftPhase.IDLE)
        first = self.gear == 1
        u_a = W(here, W(first, sh.hold_a_current_a, 0.0), u_a)
        u_b = W(here, W(first, 0.0, cal.valve.current_max_a), u_b)
        v_kmh = inp.output_speed_rad_s / m.final_drive_ratio * m.wheel_radius_m * 3.6
        go = AND(AND(here, first), AND(valid, v_kmh >= self.upshift_line(inp.throttle_pct)))
        self.target_gear = W(go, 2, self.target_gear)
        self.shift_aborted = AND(self.shift_aborted, NOT(go))
        self._enter(go, ShiftPhase.FILL, t)
        s = W(go, 0.0, s)

        # FILL: fast fill, then hold just above the kiss point; A lowered to a margin.
        tt_ho = self._handover_torque(inp, tt)
        here = self._is(ShiftPhase.FILL)
        u_a = W(here, self._current_for_kpa(self._a_pressure_for_torque(sh.a_release_margin * tt_ho / cal.design_model.gamma)), u_a)
        hold_b = self._current_for_kpa(cal.clutch_b.kiss_pressure_kpa + sh.fill_hold_margin_kpa)
        u_b = W(here, W(s < sh.fast_fill_s, sh.fast_fill_current_a, hold_b), u_b)
        done = AND(here, s >= sh.fill_s)
        self._enter(done, ShiftPhase.TORQUE, t)
        self._flare_int = W(done, 0.0, self._flare_int)
        s = W(done, 0.0, s)

        # TORQUE: B's torque ramps up to overlap x turbine torque, A follows what is left.
        here = self._is(ShiftPhase.TORQUE)
        r = xp.minimum(s / sh.torque_phase_s, 1.0)
        tb = r * sh.b_torque_overlap * tt_ho
        flare = self._flare_rad_s(inp)
        self._flare_int = W(here, self._flare_int + flare * self.T, self._flare_int)
        p_flare = sh.flare_integral_kpa_per_rad * self._flare_int + sh.flare_proportional_kpa_s_per_rad * flare
        ub_t = self._current_for_kpa(xp.maximum(self._b_pressure_for_torque(tb, mu),
                                                cal.clutch_b.kiss_pressure_kpa + sh.fill_hold_margin_kpa) + p_flare)
        ta = sh.a_release_margin * xp.maximum(tt_ho - tb, 0.0) / cal.design_model.gamma
        ua_t = W(r < 1.0, self._current_for_kpa(self._a_pressure_for_torque(ta)), 0.0)
        u_a = W(here, W(AND(flare > 0.0, r < 1.0), xp.maximum(ua_t, self._u_a), ua_t), u_a)
        u_b = W(here, ub_t, u_b)
        done = AND(here, r >= 1.0)
        self._start_inertia(done, t, x1)
        s = W(done, 0.0, s)

        # INERTIA: the paper's controller tracks the no-lurch reference to lock-up.
        here = self._is(ShiftPhase.INERTIA)
        if self.n is not None or here:
            ref_i, ref_dot_i, _ = self.reference.evaluate(s)
            _, f2 = m.f1_f2(x1, mu, tt, tl)
            x2 = inp.pressure_b_kpa if self.kind is ControllerKind.SF else z_hat
            if x2 is None:
                raise ValueError("controller sf needs the true clutch-B pressure (PLANT_Truth.PressureB), got none")
            x1c, x2c, ref_c, ref_dot_c = x1, x2, ref_i, ref_dot_i
            if cal.slip_controller.predict_bus_delay and self._delay:
                x1c, x2c = self._predict(x1, x2, mu, f2)
                ref_c, ref_dot_c, _ = self.reference.evaluate(s + self._delay * self.T)
            self._guard_oscillation(here, s >= cal.slip_controller.oscillation_blank_s)
            u_i = self.slip_ctl.step(x1c, ref_c, ref_dot_c, mu, f2, x2c, active=here, gain_scale=self.gain_scale)
            u_a = W(here, 0.0, u_a)
            u_b = W(here, u_i, u_b)
            ref, ref_dot = W(here, ref_i, ref), W(here, ref_dot_i, ref_dot)
            x2d = W(here, self.slip_ctl.terms.x2d_kpa, x2d)
            closed = inp.clutch_b_slip_rad_s <= sh.lockup_slip_rad_s
            self._lock_count = W(here, W(closed, self._lock_count + 1, 0), self._lock_count)
            done = AND(here, OR(self._lock_count >= 3, s >= cal.reference.duration_s + sh.inertia_overrun_s))
            self.slip_ctl.freeze_integral(where=done)
            self.observer.reset(z_hat, where=done)  # locked: the slip model no longer holds; valve model from here
            self._ramp_from = W(done, u_b, self._ramp_from)
            self.gear = W(done, 2, self.gear)
            self._enter(done, ShiftPhase.LOCKUP, t)
            s = W(done, 0.0, s)

        # LOCKUP ramps B to full; ABORT_RAMP does the same, three times slower, open loop.
        lock = self._is(ShiftPhase.LOCKUP)
        ramp = self._is(ShiftPhase.ABORT_RAMP)
        here = OR(lock, ramp)
        r = W(lock, xp.minimum(s / sh.lockup_ramp_s, 1.0), xp.minimum(s / (3 * sh.lockup_ramp_s), 1.0))
        u_a = W(here, 0.0, u_a)
        u_b = W(here, self._ramp_from + r * (cal.valve.current_max_a - self._ramp_from), u_b)
        done = AND(here, r >= 1.0)
        self.gear = W(done, 2, self.gear)
        self._enter(AND(done, OR(lock, valid)), ShiftPhase.IDLE, t)
        self._enter(AND(done, AND(ramp, invalid)), ShiftPhase.FAULT, t)

        here = self._is(ShiftPhase.ABORT_RETURN)
        u_a, u_b = W(here, sh.hold_a_current_a, u_a), W(here, 0.0, u_b)
        here = self._is(ShiftPhase.FAULT)
        first = self.gear == 1
        u_a = W(here, W(first, sh.hold_a_current_a, 0.0), u_a)
        u_b = W(here, W(first, 0.0, cal.valve.current_max_a), u_b)
        self.target_gear = W(self._is(ShiftPhase.IDLE), self.gear, self.target_gear)

        self._u_a, self._u_b = u_a, u_b
        self._u_b_hist.append(u_b)
        in_inertia = self._is(ShiftPhase.INERTIA)
        terms = self.slip_ctl.terms
        phase = ShiftPhase(self.phase) if self.n is None else self.phase
        return TcuOutputs(
            valve_a_current_a=u_a, valve_b_current_a=u_b, current_gear=self.gear, target_gear=self.target_gear,
            shift_phase=phase, slip_ref_rad_s=W(in_inertia, ref, 0.0),
            slip_error_rad_s=W(in_inertia, inp.clutch_b_slip_rad_s - ref, 0.0), pressure_b_est_kpa=z_hat,
            pressure_b_des_kpa=W(in_inertia, x2d, 0.0), integral_state=W(in_inertia, terms.chi, 0.0),
            fault_speed=invalid, shift_inhibit=OR(self._is(ShiftPhase.FAULT), self._is(ShiftPhase.ABORT_RETURN)),
            shift_aborted=self.shift_aborted, loop_gain_scale=self.gain_scale)

    def _guard_oscillation(self, here, armed):
        """Lower kappa2 while the commanded current rings (see SlipControllerCal)."""
        sc, W = self.cal.slip_controller, self.xp.where
        if not sc.oscillation_threshold_a:
            return
        u = self._u_b  # the last command
        hp1 = u - self._osc_lp  # two first-order high-passes: a ramp in the current passes neither
        self._osc_lp = W(here, self._osc_lp + self._osc_a_hp * hp1, self._osc_lp)
        hp = hp1 - self._osc_lp2
        self._osc_lp2 = W(here, self._osc_lp2 + self._osc_a_hp * hp, self._osc_lp2)
        self._osc_env = W(here, self._osc_env + self._osc_a_env * (abs(hp) - self._osc_env), self._osc_env)
        ringing = self.xp.logical_and(self.xp.logical_and(here, armed), self._osc_env > sc.oscillation_threshold_a)
        floor = sc.detune_min if self.kind is ControllerKind.OFB_INT else sc.detune_min_without_integral
        self.gain_scale = W(ringing, self.xp.maximum(self.gain_scale - sc.detune_rate_per_s * self.T, floor),
                            self.gain_scale)

    def _flare_rad_s(self, inp: TcuInputs):
        """How far brake A's ring turns backwards beyond the threshold (0 while A holds).
        Ring speed from the 1 ms speeds: w_r = (1+gamma) w_out - gamma w_t = w_t - (1+gamma) slip."""
        g = self.cal.design_model.gamma
        ring = inp.turbine_speed_rad_s - (1.0 + g) * inp.clutch_b_slip_rad_s
        return self.xp.maximum(-ring - self.cal.shift.flare_threshold_rad_s, 0.0)

    def _handover_torque(self, inp: TcuInputs, tt_tables):
        """Turbine torque for the A-to-B hand-over (see ShiftCal.handover_uses_engine_torque)."""
        if not self.cal.shift.handover_uses_engine_torque:
            return tt_tables
        xp = self.xp
        we = xp.maximum(inp.engine_speed_rad_s, 1.0)
        sr = xp.clip(inp.turbine_speed_rad_s / we, 0.0, 1.0)
        return self.model.torque_ratio(sr) * xp.maximum(inp.engine_torque_nm, 0.0)

    def _predict(self, x1, x2, mu, f2):
        """Slip and pressure when the command computed now starts to act: the commands
        already in flight drive the nominal valve model, the slip follows eq. (7a)."""
        m, T = self.model, self.T
        phi = self._valve_phi
        p, x1p = x2, x1
        for u in list(self._u_b_hist)[-self._delay:]:
            p_next = phi * p + (1.0 - phi) * self.cal.valve.gain_kpa_per_a * u
            x1p = x1p + T * (m.a1 * mu * 0.5 * (p + p_next) + f2)
            p = p_next
        return x1p, p

    def _start_inertia(self, where, t: float, x1):
        if self.n is None and not where:
            return
        hist = self._slip_hist
        v0 = (hist[-1] - hist[0]) / ((len(hist) - 1) * self.T) if len(hist) > 1 else 0.0 * x1
        self.reference.start(x1, v0, where=where)
        self.slip_ctl.reset(where=where)  # integral reset at the inertia-phase start
        self.observer.engage(where=where)
        self._osc_lp = self.xp.where(where, self._u_b, self._osc_lp)
        self._osc_lp2 = self.xp.where(where, 0.0, self._osc_lp2)
        self._osc_env = self.xp.where(where, 0.0, self._osc_env)
        self.gain_scale = self.xp.where(where, 1.0, self.gain_scale)
        self._lock_count = self.xp.where(where, 0, self._lock_count)
        self._enter(where, ShiftPhase.INERTIA, t)


_SHARED = object()  # marks what is not per-variant state (calibration, model, constants)


def _stack_rows(vals, rows, ns, top=True):
    """Per-variant state of several logics (arrays of their n, deques/tuples of them),
    laid end to end and taken at ``rows``. Anything else: _SHARED at the top level (the new
    logic keeps its own), the first logic's value inside a container."""
    v = vals[0]
    if isinstance(v, np.ndarray) and v.shape == (ns[0],):
        return np.concatenate(vals)[rows]
    if isinstance(v, deque):
        return deque((_stack_rows(list(xs), rows, ns, False) for xs in zip(*vals, strict=True)), maxlen=v.maxlen)
    if isinstance(v, tuple) and not hasattr(v, "_fields"):
        return tuple(_stack_rows(list(xs), rows, ns, False) for xs in zip(*vals, strict=True))
    if isinstance(v, SlipControlTerms):
        return SlipControlTerms(*(_stack_rows([getattr(x, f.name) for x in vals], rows, ns, False) for f in fields(v)))
    return _SHARED if top else v
