"""The 2->1 downshift sequence (coast near standstill, or under power): compiled, inlined into
tcu.core.step, over the core's constant and state records, time passed in.

The off-going clutch B lets the turbine rise to the 1st-gear speed under slip control, and
brake A picks up at synchronism (docs/controller.md, "The downshift"). Near standstill the
coast downshift is driven the same way: with the engine at idle the converter's creep
torque, not the vehicle, drives the freed turbine up, so it is a low power-on shift for the
gearbox, and an A that only caught the ring at zero would let the turbine overshoot and lock
with a jolt.

- FILL: A fast-filled, then held just above its kiss point; B stays full (2nd holds);
- TORQUE: B falls to the pressure that just carries the turbine torque (the release), until
  its modelled pressure is within ``dn_band`` of that (at most twice torque_phase_s);
- INERTIA: the paper's backstepping law on B (the same design model: B slipping, A open)
  tracks x1_ref = x_sync - d_ref, where x_sync = w_out / gamma is the slip of 1st gear
  (ring at rest; w_out low-passed: raw, it closes a loop through the drive shaft that the
  design model does not have) and d_ref the no-lurch cubic (tcu.reference) from the distance to
  synchronism at the phase start down to zero. Synchronism: that distance within
  ``lockup_slip`` for 3 samples, or the reference's time plus ``inertia_overrun_s``;
- LOCKUP: A ramps to its holding current while B's law keeps the turbine at x_sync, then B
  ramps out; 1st gear.

Not carried over from the upshift: the bus-delay prediction, the limit-cycle guard and the
input-gain adaptation (each was tuned on the upshift's 200 rad/s of slip; the downshift's is
a quarter of that near standstill).
"""
from __future__ import annotations

from numba import njit

from . import reference, slip_controller
from .core_layout import FILL, INERTIA, LOCKUP, TORQUE


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


@njit(cache=True, inline="always")
def _current_for_kpa(c, p):
    return _clip(p / c.valve_gain, c.u_min, c.u_max)


@njit(cache=True, inline="always")
def sync_distance(c, x1, w_out):
    """How far B's slip is from 1st gear's (brake A's ring speed over gamma, rad/s)."""
    return w_out / c.gamma - x1


@njit(cache=True, inline="always")
def step(c, s, t, t_in, x1, w_out, mu, f2, x2, b_hold_kpa):
    """One sample of the downshift's FILL .. LOCKUP; returns (u_a, u_b, x1_ref, x2d, in
    inertia). ``b_hold_kpa``: B's pressure that carries the turbine torque now."""
    a_kiss = _current_for_kpa(c, c.kiss_a)  # stroked, at its kiss point: no torque before synchronism
    u_a, u_b, ref, x2d, inertia = s.u_a, s.u_b, 0.0, 0.0, False
    if s.phase == FILL:
        u_a = c.fast_fill_current if t_in < c.fast_fill_s else a_kiss
        u_b = c.u_max
        if t_in >= c.fill_s:
            s.phase, s.phase_t0 = TORQUE, t
            s.ramp_from2 = s.u_b
            t_in = 0.0
    if s.phase == TORQUE:
        r = t_in / c.torque_phase_s
        u_a = a_kiss
        u_b = s.ramp_from2 + (r if r < 1.0 else 1.0) * (_current_for_kpa(c, b_hold_kpa) - s.ramp_from2)
        if r >= 1.0 and (x2 <= b_hold_kpa + c.dn_band or r >= 2.0):
            reference.start(c, s, sync_distance(c, x1, w_out), 0.0, c.ref_duration)
            s.dn_wf = w_out
            slip_controller.reset(s)
            s.engaged = 1  # the observer runs eq. (5): B slips from here
            s.lock_count = 0
            s.phase, s.phase_t0 = INERTIA, t
            t_in = 0.0
    if s.phase == INERTIA or s.phase == LOCKUP:
        d_ref, d_ref_dot, _ = reference.evaluate(c, s, t_in if s.phase == INERTIA else s.ref_T)
        s.dn_wf = s.dn_wf + c.dn_wf_alpha * (w_out - s.dn_wf)
        ref = s.dn_wf / c.gamma - d_ref
        # the pressure loop detuned (shift_schedule.downshift_gain_scale): B near its kiss
        # point at full kappa2 sticks and breaks away in a 25 Hz limit cycle
        u_b = slip_controller.law(c, s, x1, ref, -d_ref_dot, mu, f2, x2, c.dn_gain, 1.0)
        # never below B's kiss point: let go of, B still has to hold the turbine back at
        # synchronism, and a drained B takes its fill time to bite again (the ring overshot)
        b_kiss = _current_for_kpa(c, c.kiss_b)
        if u_b < b_kiss:
            u_b = b_kiss
        x2d = s.x2d_t
        inertia = s.phase == INERTIA
    if s.phase == INERTIA:
        u_a = a_kiss
        s.lock_count = s.lock_count + 1 if abs(sync_distance(c, x1, w_out)) <= c.lockup_slip else 0
        if s.lock_count >= 3 or t_in >= s.ref_T + c.inertia_overrun_s:
            s.frozen = 1
            s.ramp_from = a_kiss
            s.phase, s.phase_t0 = LOCKUP, t
            t_in = 0.0
    if s.phase == LOCKUP:
        r = t_in / c.lockup_ramp_s
        u_a = s.ramp_from + (r if r < 1.0 else 1.0) * (c.hold_a - s.ramp_from)
        if r < 1.0:
            s.ramp_from2 = u_b
        else:  # A holds: B ramps out, 1st gear
            s.engaged = 0
            u_b = s.ramp_from2 * (2.0 - r if r < 2.0 else 0.0)
            if r >= 2.0:
                s.gear = 1
    return u_a, u_b, ref, x2d, inertia


@njit(cache=True, inline="always")
def abort_ramp(c, s, t_in):
    """The speeds failed in the inertia phase or lock-up: finish into 1st open loop, three
    times slower (A from where it was to its holding current, B from where it was to 0)."""
    r = t_in / (3 * c.lockup_ramp_s)
    if r > 1.0:
        r = 1.0
    u_a = s.ramp_from + r * (c.hold_a - s.ramp_from)
    u_b = s.ramp_from2 * (1.0 - r)
    if r >= 1.0:
        s.gear = 1
    return u_a, u_b
