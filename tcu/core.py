"""The TCU's logic as compiled functions over state arrays (numba), for N variants.

One variant is one row of: its constants ``c`` (calibration and design model, a record; the
controller kind is one of them), its state ``s`` (a record), its lookup tables and two
histories (the B commands in flight, the slip for the start rate); their layout and
``constants``: tcu.core_layout. ``step(arrays, inp, out, i)`` takes variant i through one
sample: the real-time TCU is N = 1, a batch loops over i.

The sequencer is what it is, a state machine per variant, one block per phase in phase
order, so a variant that changes phase runs the next phase's block in the same sample:

  IDLE(1st) --shift map--> FILL --fill_s--> TORQUE --torque_phase_s--> INERTIA
  --|slip| < lockup_slip (3 samples) or time limit--> LOCKUP --lockup_ramp_s--> IDLE(2nd)

Sensor faults (speeds_valid false) first: outside a shift -> FAULT, in FILL/TORQUE ->
ABORT_RETURN, in INERTIA/LOCKUP -> ABORT_RAMP (tcu.logic has the story).

The inertia phase is the paper's controller: reduced-order pressure observer (eq. 5,
integrated exactly over the sample, tcu/observer.py), no-lurch cubic reference, the
backstepping law with dynamic-surface filter and integral action (eqs. 9, 12, 14, 15, 26,
tcu/slip_controller.py), the one-sample bus-delay prediction, the limit-cycle guard and,
for ofb-int, the input-gain adaptation (theta: the observer's torque-equivalent pressure
against the nominal valve model, least squares; the law divides the current by it).

The arithmetic is written operation for operation as the pure-Python logic it replaced
(commit ddae076), so the two agree bit for bit (tests/test_parity.py).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from numba import njit

from dbc.numba_cache import drop_stale

from . import core_layout, downshift, observer, phases, reference, shift_schedule, slip_controller
from .calibration import Calibration
from .phases import ControllerKind
from .shift_schedule import ShiftSchedule
# the data layout (tcu.core_layout), re-exported: callers read it from here
from .core_layout import (ABORT_RAMP, ABORT_RETURN, COAST_DOWN, CONST_DTYPE, FAULT, FILL, I, IDLE,  # noqa: F401
                          INERTIA, POWER_ON_DOWN,
                          INPUT_FIELDS, LOCKUP, N_TABLES, NO_SHIFT, O, OFB_INT, OUTPUT_FIELDS, POWER_OFF_UP,
                          POWER_ON_UP, SF, STATE_DTYPE, T_DOWN, T_KF, T_MU, T_TR, T_UP, TORQUE, TcuArrays,
                          _tables, constants, constants_records, default_schedule, table_rows)

# the modules step() compiles in (numba checks only this file against its cache)
CACHE_SOURCES = [m.__file__ for m in (core_layout, downshift, observer, phases, reference, shift_schedule,
                                         slip_controller)]
drop_stale(__file__, CACHE_SOURCES)


def build(cals: Sequence[Calibration], kinds: Sequence[ControllerKind],
          schedules: Sequence[ShiftSchedule] | None = None) -> TcuArrays:
    """Arrays for the variants (calibration, controller kind and shift schedule each; default
    schedule: the shipped one), at power-on."""
    n = len(cals)
    if n != len(kinds):
        raise ValueError(f"tcu: {n} calibrations but {len(kinds)} controller kinds")
    schedules = list(schedules) if schedules is not None else [default_schedule()] * n
    if n != len(schedules):
        raise ValueError(f"tcu: {n} calibrations but {len(schedules)} shift schedules")
    consts = [constants(c, k, sc) for c, k, sc in zip(cals, kinds, schedules)]
    c = constants_records(consts)
    L = max(len(x) for cal, sc in zip(cals, schedules) for x, _ in _tables(cal, sc))
    tx, ty, tn = np.zeros((n, N_TABLES, L)), np.zeros((n, N_TABLES, L)), np.zeros((n, N_TABLES), np.int64)
    for i, (cal, sc) in enumerate(zip(cals, schedules)):
        tx[i], ty[i], tn[i] = table_rows(cal, sc, L)
    uh = np.zeros((n, max(d["delay"] for d in consts) + 1))
    sh = np.zeros((n, max(d["window"] for d in consts) + 1))
    arrays = TcuArrays(c, np.zeros(n, STATE_DTYPE), tx, ty, tn, uh, sh)
    for i in range(n):
        power_on(arrays.c, arrays.s, arrays.uh, arrays.sh, i)
    return arrays


# --- compiled logic ----------------------------------------------------------------------
@njit(cache=True, inline="always")
def _interp(x, tx, ty, tn, j):
    """Table j at x, linear between breakpoints and clamped beyond (NaN stays NaN)."""
    n = tn[j]
    if x <= tx[j, 0]:
        return ty[j, 0]
    if x >= tx[j, n - 1]:
        return ty[j, n - 1]
    if x != x:
        return x
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if x < tx[j, mid]:
            hi = mid
        else:
            lo = mid + 1
    x0, x1 = tx[j, lo - 1], tx[j, lo]
    f0, f1 = ty[j, lo - 1], ty[j, lo]
    return f0 + (f1 - f0) * (x - x0) / (x1 - x0)


@njit(cache=True, inline="always")
def _max(a, b):
    return a if a > b else b


@njit(cache=True, inline="always")
def _min(a, b):
    return a if a < b else b


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


@njit(cache=True)
def power_on(C, S, UH, SH, i):
    """Variant i at power-on: 1st gear, brake A held, clutch B empty, observer open loop."""
    c, s = C[i], S[i]
    s.gear = 1
    s.target_gear = 1
    s.phase = IDLE
    s.phase_t0 = 0.0
    s.shift_aborted = 0
    s.u_a = c.hold_a
    s.u_b = 0.0
    s.lock_count = 0
    s.ramp_from = 0.0
    s.ramp_from2 = 0.0
    s.flare_int = 0.0
    s.osc_lp = 0.0
    s.osc_lp2 = 0.0
    s.osc_env = 0.0
    s.osc_sign = 0
    s.osc_rev = 0
    s.gain_scale = 1.0
    s.theta = 1.0
    s.zm = 0.0
    s.sxx = 0.0
    s.sxy = 0.0
    s.z_hat = 0.0
    s.engaged = 0
    s.has_prev = 0
    s.x0 = 0.0
    s.v0 = 0.0
    s.c2 = 0.0
    s.c3 = 0.0
    s.ref_T = c.ref_duration
    s.chi = 0.0
    s.x2d = 0.0
    s.initialized = 0
    s.frozen = 0
    s.y_n = 0
    UH[i, :] = 0.0
    s.uh_pos = 0
    s.sh_start = 0
    s.sh_count = 0
    s.shift_type = NO_SHIFT
    # the shift schedule: no shift made yet, the pedal filter starts at the first sample
    s.sc_init = 0
    s.sc_kick = 0
    s.sc_shifted = 0
    s.sc_last_dir = 0
    s.sc_req = 1
    s.sc_from_gear = 1
    s.sc_reason = 0
    s.sc_pf = 0.0
    s.sc_gear_t0 = 0.0
    s.sc_last_pedal = 0.0
    s.sc_start_pedal = 0.0


@njit(cache=True, inline="always")
def _window_rate(sh, s, w1, T):
    """The slip's rate over the start-rate window (its oldest and newest samples; at least two)."""
    first_x = sh[s.sh_start]
    last_x = sh[(s.sh_start + s.sh_count - 1) % w1]
    return (last_x - first_x) / ((s.sh_count - 1) * T)


@njit(cache=True, inline="always")
def _current_for_kpa(c, p):
    return _clip(p / c.valve_gain, c.u_min, c.u_max)


@njit(cache=True, inline="always")
def _b_pressure_for_torque(c, torque, mu):
    return c.kiss_b + _max(torque, 0.0) / (mu * c.r_b * c.n_b * c.a_b * 1000.0)


@njit(cache=True, inline="always")
def _a_pressure_for_torque(c, torque):
    return c.kiss_a + _max(torque, 0.0) / (c.mu_a_static * c.r_a * c.n_a * c.a_a * 1000.0)


@njit(cache=True)
def step(C, S, TX, TY, TN, UH, SH, inp, out, i):
    """Variant i through one sample: inputs inp[i] (INPUT_FIELDS), outputs into out[i]."""
    c, s = C[i], S[i]
    tx, ty, tn = TX[i], TY[i], TN[i]
    uh, sh = UH[i], SH[i]
    row = inp[i]
    t = row[0]
    wt_in = row[1]
    x1 = row[2]
    we_in = row[3]
    w_out = row[4]
    te_in = row[6]
    p_true = row[7]
    valid = row[8] != 0.0
    age = row[9]
    driver_ok = row[13] != 0.0
    pedal = row[10] if driver_ok else 0.0   # the substitute of an invalid or missing driver frame
    T = c.T

    # the speeds' samples: each new one (its time t - age) is kept with the one before it; one
    # older than this step (its frame late, lost or rejected on the bus: the node tells by how
    # much) is carried to now along the trend of those two, for at most age_max
    if s.y_n == 0 or t - age > s.y_t + 0.5 * T:
        s.y_t0, s.y_wt0, s.y_x10 = s.y_t, s.y_wt, s.y_x1
        s.y_t, s.y_wt, s.y_x1 = t - age, wt_in, x1
        s.y_n = _min(s.y_n + 1, 2)
    if age > 0.0 and c.predict_age and s.y_n == 2:
        a = _min(age, c.age_max) / (s.y_t - s.y_t0)
        wt_in = wt_in + a * (s.y_wt - s.y_wt0)
        x1 = x1 + a * (s.y_x1 - s.y_x10)

    # design-model terms from the lookup tables
    mu = _max(_interp(abs(x1), tx, ty, tn, T_MU), c.mu_min)
    we = _max(we_in, 1.0)
    sr = _clip(wt_in / we, 0.0, 1.0)
    tt = _interp(sr, tx, ty, tn, T_TR) * (we / _interp(sr, tx, ty, tn, T_KF)) ** c.pump_exponent
    v = w_out / c.final_drive * c.wheel_radius
    tl = (c.road_const + c.road_quad * v * v) * c.wheel_radius / c.final_drive
    # slip history for the start rate (with brake A's backward turning taken out)
    hist_x = _min(x1, wt_in / c.one_plus_gamma) if c.without_flare else x1
    w1 = sh.shape[0] if c.window + 1 > sh.shape[0] else c.window + 1
    if s.sh_count < w1:
        sh[(s.sh_start + s.sh_count) % w1] = hist_x
        s.sh_count += 1
    else:
        sh[s.sh_start] = hist_x
        s.sh_start = (s.sh_start + 1) % w1

    # observer first: it advances to this sample with the current that acted over the
    # last one (our command from delay+1 ticks ago: the oldest in the history)
    nh = c.delay + 1
    f1, f2 = observer.f1_f2(c, mu, tt, tl)
    z_hat = observer.update(c, s, wt_in, x1, mu, f1, f2, uh[s.uh_pos])

    # sensor faults and recovery, before the sequence
    ph = s.phase
    if not valid:
        if ph == FILL or ph == TORQUE:  # back to the gear the shift started in
            s.shift_aborted = 1
            s.target_gear = s.gear
            s.engaged = 0
            s.phase, s.phase_t0 = ABORT_RETURN, t
        elif ph == INERTIA or ph == LOCKUP:  # on into the new gear, open loop
            s.shift_aborted = 1 if ph == INERTIA else 0   # a fault in lock-up aborts nothing
            if s.target_gear < s.gear:  # a downshift ramps A in and B out
                s.ramp_from, s.ramp_from2 = s.u_a, s.u_b
            else:
                s.ramp_from = s.u_b
            s.phase, s.phase_t0 = ABORT_RAMP, t
        elif ph == IDLE:
            s.phase, s.phase_t0 = FAULT, t
    elif ph == FAULT or ph == ABORT_RETURN or (ph == ABORT_RAMP and s.gear == s.target_gear):
        s.phase, s.phase_t0 = IDLE, t

    t_in = t - s.phase_t0
    ref = 0.0
    x2d = 0.0
    u_a, u_b = s.u_a, s.u_b

    # the shift schedule asks for a gear (tcu/shift_schedule.py): not while the driver's
    # demand or the speeds are invalid (the gear is held), nor while a shift runs
    v_kmh = w_out / c.final_drive * c.wheel_radius * 3.6
    running = not (s.phase == IDLE or s.phase == FAULT)
    shift_schedule.decide(c, s, t, pedal, v_kmh, row[12], valid and driver_ok, running,
                          _interp(pedal, tx, ty, tn, T_UP), _interp(pedal, tx, ty, tn, T_DOWN))

    # IDLE: hold the gear; a shift the schedule asks for starts its sequence: in 1st the
    # upshift, in 2nd the downshift (tcu/downshift.py)
    if s.phase == IDLE:
        first = s.gear == 1
        u_a = c.hold_a if first else 0.0
        u_b = 0.0 if first else c.u_max
        if s.sc_req != s.gear:
            s.target_gear = s.sc_req
            s.shift_aborted = 0
            # the type by the pedal (the one upshift sequence is the paper's power-on one)
            power = pedal >= c.sc_power_on
            if s.sc_req > s.gear:
                s.shift_type = POWER_ON_UP if power else POWER_OFF_UP
            else:
                s.shift_type = POWER_ON_DOWN if power else COAST_DOWN
            shift_schedule.shift_started(s, pedal)
            s.phase, s.phase_t0 = FILL, t
            t_in = 0.0
    down = s.target_gear < s.gear
    power_off = s.shift_type == POWER_OFF_UP
    start_inertia = False
    # the driver's change of mind: a 2->1 the schedule has called off (the pedal released, 2nd
    # above the up line: tcu/shift_schedule.py) before its lock-up goes back to 2nd. From the
    # fill or the torque phase at once (B still holds 2nd); from the inertia phase under slip
    # control, B's law tracking a no-lurch reference back to zero slip as in an upshift
    returning = down and s.sc_req == s.gear and s.phase != LOCKUP
    if returning:
        s.target_gear = s.gear
        down = False
        if s.phase == INERTIA:
            start_inertia = True
        else:
            s.phase, s.phase_t0 = IDLE, t
            u_a, u_b = 0.0, c.u_max

    # hand-over torque: the engine's reported torque x the converter torque ratio
    if c.handover_engine:
        tt_ho = _interp(sr, tx, ty, tn, T_TR) * _max(te_in, 0.0)
    else:
        tt_ho = tt

    if down and (s.phase == FILL or s.phase == TORQUE or s.phase == INERTIA or s.phase == LOCKUP):
        u_a, u_b, ref, x2d, _ = downshift.step(c, s, t, t_in, x1, w_out, mu, f2, z_hat,
                                               _b_pressure_for_torque(c, tt_ho, mu))
        if s.gear == 1:
            s.phase, s.phase_t0 = IDLE, t

    # FILL: fast fill, then hold just above the kiss point; A lowered to a margin. The
    # power-off upshift has no torque to hand over: A keeps a margin over the engine's drag,
    # B waits just above its kiss point (the power-on margin would already pull the turbine
    # down), and the inertia phase follows the fill (docs/controller.md)
    if s.phase == FILL and not down:
        if power_off:
            u_a = _current_for_kpa(c, _a_pressure_for_torque(c, c.a_release_margin * abs(te_in) / c.gamma))
            # past the fill time B's hold rises until B bites: a weak valve or a stiff spring
            # left it short of its kiss point, still stroking when the law asked for torque
            ramp = c.po_fill_ramp * _max(t_in - c.fill_s, 0.0)
            hold_b = _current_for_kpa(c, c.kiss_b + c.po_fill_margin + ramp)
            s.po_xmax = x1 if t_in < c.fast_fill_s else _max(s.po_xmax, x1)
        else:
            u_a = _current_for_kpa(c, _a_pressure_for_torque(c, c.a_release_margin * tt_ho / c.gamma))
            hold_b = _current_for_kpa(c, c.kiss_b + c.fill_hold_margin)
        u_b = c.fast_fill_current if t_in < c.fast_fill_s else hold_b
        if power_off:
            if t_in >= c.fill_s and (x1 < s.po_xmax - c.po_bite or t_in >= c.po_fill_max):
                start_inertia = True
        elif t_in >= c.fill_s:
            s.phase, s.phase_t0 = TORQUE, t
            s.flare_int = 0.0
            t_in = 0.0

    # TORQUE: B's torque ramps up to overlap x turbine torque, A follows what is left;
    # a flare (brake A's ring turning backwards) adds to B and stops A's release
    if s.phase == TORQUE and not down:
        r = _min(t_in / c.torque_phase_s, 1.0)
        tb = r * c.overlap * tt_ho
        ring = wt_in - c.one_plus_gamma * x1
        flare = _max(-ring - c.flare_threshold, 0.0)
        s.flare_int = s.flare_int + flare * T
        p_flare = c.flare_integral * s.flare_int + c.flare_proportional * flare
        ub_t = _current_for_kpa(c, _max(_b_pressure_for_torque(c, tb, mu), c.kiss_b + c.fill_hold_margin) + p_flare)
        ta = c.a_release_margin * _max(tt_ho - tb, 0.0) / c.gamma
        ua_t = _current_for_kpa(c, _a_pressure_for_torque(c, ta)) if r < 1.0 else 0.0
        u_a = _max(ua_t, s.u_a) if (flare > 0.0 and r < 1.0) else ua_t
        u_b = ub_t
        start_inertia = r >= 1.0
    if start_inertia:
        # inertia-phase start: the cubic from the slip and its rate over the window
        v0 = _window_rate(sh, s, w1, T) if s.sh_count > 1 else 0.0 * x1
        if power_off:
            # with the foot off nothing drives the slip up: a rising slip over the window is
            # the driveline's tip-out swing, and a cubic that climbed with it ran away from B.
            # A B that has just bitten pulls the slip down fast: a cubic that dived with it
            # reached zero in a fraction of its time. So the start rate is at most the mean one
            v0 = _min(_max(v0, -x1 / c.po_ref_T), 0.0)
        # the power-off upshift's own reference: longer, so that B pulls the turbine (and
        # the engine behind it) down gently: its torque pushes the coasting car forward
        reference.start(c, s, x1, v0, c.po_ref_T if power_off else c.ref_duration)
        slip_controller.reset(s)   # integral reset at the inertia-phase start
        s.engaged = 1        # the observer runs eq. (5) from here
        s.osc_lp = s.u_b
        s.osc_lp2 = 0.0
        s.osc_env = 0.0
        s.osc_sign = 0
        s.osc_rev = 0
        # the power-off upshift's pressure loop (and a called-off downshift's) detuned like the
        # downshift's: B just above its kiss point at the full kappa2 sticks and breaks away
        s.gain_scale = c.dn_gain if (power_off or returning) else 1.0
        s.theta = 1.0        # input-gain estimate: starts at the design model's
        s.zm = z_hat
        s.sxx = 0.0
        s.sxy = 0.0
        s.lock_count = 0
        s.phase, s.phase_t0 = INERTIA, t
        t_in = 0.0

    # INERTIA: the paper's controller tracks the no-lurch reference to lock-up
    if s.phase == INERTIA and not down:
        ref_i, ref_dot_i, _ = reference.evaluate(c, s, t_in)
        if c.kind == SF:
            if p_true != p_true:
                raise ValueError("controller sf needs the true clutch-B pressure (PLANT_Truth.PressureB), got none")
            x2 = p_true
        else:
            x2 = z_hat
        if c.adapt:
            # input-gain estimate: the observer's torque-equivalent pressure against the
            # nominal valve model driven by the same current (least squares, forgetting)
            phi_v = c.valve_phi
            s.zm = phi_v * s.zm + (1.0 - phi_v) * c.valve_gain * uh[s.uh_pos]
            if t_in >= c.adapt_blank:
                if s.sxx == 0.0:  # prior: theta = 1 with the weight of adapt_prior samples
                    s.sxx = c.adapt_prior * s.zm * s.zm
                    s.sxy = s.sxx
                s.sxx = c.adapt_forget * s.sxx + s.zm * s.zm
                s.sxy = c.adapt_forget * s.sxy + s.zm * x2
                if s.sxx > 0.0:
                    s.theta = _clip(s.sxy / s.sxx, c.adapt_min, c.adapt_max)
        x1c, x2c, ref_c, ref_dot_c = x1, x2, ref_i, ref_dot_i
        if c.predict and c.delay:
            # slip and pressure when the command computed now starts to act: the commands
            # already in flight drive the nominal valve model, the slip follows eq. (7a)
            phi_v = c.valve_phi
            p, x1p = x2, x1
            for j in range(1, nh):
                u = uh[(s.uh_pos + j) % nh]
                p_next = phi_v * p + (1.0 - phi_v) * s.theta * c.valve_gain * u
                x1p = x1p + T * (c.a1 * mu * 0.5 * (p + p_next) + f2)
                p = p_next
            x1c, x2c = x1p, p
            ref_c, ref_dot_c, _ = reference.evaluate(c, s, t_in + c.delay * T)
        # limit-cycle guard: lower kappa2 while the commanded current rings
        if c.osc_threshold:
            hp1 = s.u_b - s.osc_lp   # two first-order high-passes: a ramp passes neither
            s.osc_lp = s.osc_lp + c.osc_a_hp * hp1
            hp = hp1 - s.osc_lp2
            s.osc_lp2 = s.osc_lp2 + c.osc_a_hp * hp
            s.osc_env = s.osc_env + c.osc_a_env * (abs(hp) - s.osc_env)
            # a ring, not the step into the phase: hp past the threshold with alternating
            # signs, osc_reversals times (0: the envelope alone decides)
            sg = 1 if hp > c.osc_threshold else (-1 if hp < -c.osc_threshold else 0)
            if sg != 0 and sg != s.osc_sign:
                if s.osc_sign != 0:
                    s.osc_rev += 1
                s.osc_sign = sg
            if t_in >= c.osc_blank and s.osc_env > c.osc_threshold and s.osc_rev >= c.osc_reversals:
                s.gain_scale = _max(s.gain_scale - c.detune_rate * T, c.detune_floor)
        u_i = slip_controller.law(c, s, x1c, ref_c, ref_dot_c, mu, f2, x2c, s.gain_scale, s.theta)
        x2d = s.x2d_t
        u_a = 0.0
        u_b = u_i
        ref = ref_i
        s.lock_count = s.lock_count + 1 if x1 <= c.lockup_slip else 0
        if s.lock_count >= 3 or t_in >= s.ref_T + c.inertia_overrun_s:
            s.frozen = 1         # integral stops at lock-up
            s.engaged = 0        # locked: the slip model no longer holds; valve model from here
            s.ramp_from = u_b
            s.gear = 2
            s.phase, s.phase_t0 = LOCKUP, t
            t_in = 0.0

    # LOCKUP ramps B to full; ABORT_RAMP does the same, three times slower, open loop
    ph = s.phase
    if down and ph == ABORT_RAMP:
        u_a, u_b = downshift.abort_ramp(c, s, t - s.phase_t0)
        if s.gear == 1:
            s.phase, s.phase_t0 = (IDLE if valid else FAULT), t
    elif not down and (ph == LOCKUP or ph == ABORT_RAMP):
        if ph == LOCKUP:
            r = _min(t_in / c.lockup_ramp_s, 1.0)
        else:
            r = _min(t_in / (3 * c.lockup_ramp_s), 1.0)
        u_a = 0.0
        u_b = s.ramp_from + r * (c.u_max - s.ramp_from)
        if r >= 1.0:
            s.gear = 2
            if ph == LOCKUP or valid:
                s.phase, s.phase_t0 = IDLE, t
            else:
                s.phase, s.phase_t0 = FAULT, t
    if s.phase == ABORT_RETURN:  # the gear the shift started in
        u_a, u_b = (c.hold_a, 0.0) if s.gear == 1 else (0.0, c.u_max)
    if s.phase == FAULT:
        first = s.gear == 1
        u_a = c.hold_a if first else 0.0
        u_b = 0.0 if first else c.u_max
    if s.phase == IDLE or s.phase == FAULT:
        s.shift_type = NO_SHIFT
    if s.phase == IDLE:
        s.target_gear = s.gear
        shift_schedule.back_in_idle(s, t)

    s.u_a, s.u_b = u_a, u_b
    uh[s.uh_pos] = u_b           # the newest replaces the oldest
    s.uh_pos = (s.uh_pos + 1) % nh
    o = out[i]
    in_inertia = s.phase == INERTIA
    o[0] = u_a
    o[1] = u_b
    o[2] = s.gear
    o[3] = s.target_gear
    o[4] = s.phase
    o[5] = ref if in_inertia else 0.0
    o[6] = x1 - ref if in_inertia else 0.0
    o[7] = z_hat
    o[8] = x2d if in_inertia else 0.0
    o[9] = s.chi_t if in_inertia else 0.0
    o[10] = 0.0 if valid else 1.0
    o[11] = 1.0 if (s.phase == FAULT or s.phase == ABORT_RETURN or (s.phase == IDLE and not driver_ok)) else 0.0
    o[12] = s.shift_aborted
    o[13] = s.gain_scale
    o[14] = s.shift_type
    o[15] = s.sc_reason
    o[16] = 0.0 if driver_ok else 1.0
    o[17] = s.sc_req


@njit(cache=True)
def step_all(C, S, TX, TY, TN, UH, SH, inp, out):
    for i in range(C.shape[0]):
        step(C, S, TX, TY, TN, UH, SH, inp, out, i)


@njit(cache=True)
def lookup(TX, TY, TN, i, j, x):
    """Table j of variant i at x (T_MU, T_KF, T_TR, T_UP), as the logic reads it."""
    return _interp(x, TX[i], TY[i], TN[i], j)


def warm_up() -> None:
    """Compile (or load from the cache) every compiled function, once, before any loop."""
    a = build([Calibration()], [ControllerKind.OFB_INT])
    x, y = np.zeros((1, len(INPUT_FIELDS))), np.zeros((1, len(OUTPUT_FIELDS)))
    step(*a, x, y, 0)
    step_all(*a, x, y)
    lookup(a.tx, a.ty, a.tn, 0, T_MU, 1.0)
    observer.update_at(a.c, a.s, 0, 1.0, 1.0, 0.1, 1.0, 1.0, 0.0)
    reference.start_at(a.c, a.s, 0, 1.0, 0.0, 0.3)
    reference.evaluate_at(a.c, a.s, 0, 0.0)
    slip_controller.law_at(a.c, a.s, 0, 1.0, 1.0, 0.0, 0.1, 0.0, 0.0, 1.0)
    power_on(a.c, a.s, a.uh, a.sh, 0)
