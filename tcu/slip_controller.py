"""Backstepping clutch-slip controller with dynamic-surface filter and integral action
(compiled; gains in the constants record, state and terms in the state record, tcu.core).

Derivation (design model (7), x1 = slip, x2 = p_B/1000 ... here p_B in kPa):
    x1' = a1 mu(x1) x2 + f2,      x2' = a2 x2 + b22 u
    e1 = x1 - x1d,  chi = int e1 dt
    virtual control (eq. 26):  x2bar = (-k1 e1 - f2 + x1d' - h chi) / (a1 mu)
        with V1 = h chi^2/2 + e1^2/2:  V1' = e1 (a1 mu e2 - k1 e1)
    DSC filter (eq. 15):       tau2 x2d' + x2d = x2bar
    e2 = x2 - x2d, V2 = V1 + e2^2/2:  V2' = -k1 e1^2 + e2 (a1 mu e1 + a2 x2 + b22 u - x2d')
    control (eqs. 12/14):      u = (-k2 e2 - a1 mu e1 - a2 x2 + x2d') / b22
        giving V2' = -k1 e1^2 - k2 e2^2  (exactly, if x2d' is the true derivative).
Eq. (27) as printed puts (a1 mu e1 - a2 x2 + x2d') under one minus sign, which flips the
signs of the a2 x2 and x2d' terms; the law here is (14) with x2d taken from (26), which
is what the Lyapunov argument gives. h = 0 is the controller without integral action.

With the input-gain adaptation (ofb-int), u is divided by theta, the estimated ratio of the
plant's torque per ampere to the design model's (b22 -> theta b22); theta = 1 is the law above.

Saturation: u is clipped to the valve's current range and the integral is frozen while it
is clipped (anti-windup), and at lock-up (``s.frozen``). x2bar is clamped to the physical
pressure range; mu comes in floored (``mu_min``), away from zero in the division.
"""
from __future__ import annotations

from numba import njit

TERMS = ("e1", "e2", "x2_bar", "x2d_t", "x2d_dot", "chi_t", "u_raw", "u_t", "saturated")


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


@njit(cache=True)
def reset(s):
    """Integral and DSC filter back to their start (at the inertia-phase start)."""
    s.chi = 0.0
    s.initialized = 0
    s.frozen = 0


@njit(cache=True)
def law(c, s, x1, x1d, x1d_dot, mu, f2, x2, gain_scale, theta=1.0):
    """One sample: slip x1, reference and its rate, mu(x1), f2, pressure x2 (true or
    estimated). Returns the saturated valve current; the terms go to the state record.
    gain_scale < 1 detunes the pressure loop: kappa2 times it. theta: the estimated input
    gain of the valve and clutch against the design model's (1: the paper's law)."""
    k2 = c.k2 * gain_scale
    e1 = x1 - x1d
    a1mu = c.a1 * mu
    x2_bar = _clip((-c.k1 * e1 - f2 + x1d_dot - c.h * s.chi) / a1mu, 0.0, c.x2_max)
    x2d = s.x2d if s.initialized else x2_bar  # eq. (15) initial condition
    x2d_dot = (x2_bar - x2d) / c.tau2
    e2 = x2 - x2d
    u_raw = (-k2 * e2 - a1mu * e1 - c.a22 * x2 + x2d_dot) / (c.b2 * theta)
    u = _clip(u_raw, c.u_min, c.u_max)
    saturated = u != u_raw
    if c.h and not (saturated or s.frozen):
        s.chi = s.chi + e1 * c.T
    s.e1, s.e2, s.x2_bar, s.x2d_t, s.x2d_dot = e1, e2, x2_bar, x2d, x2d_dot
    s.chi_t, s.u_raw, s.u_t, s.saturated = s.chi, u_raw, u, saturated
    s.x2d = x2d + c.alpha * (x2_bar - x2d)  # exact ZOH step of the DSC filter
    s.initialized = 1
    return u


@njit(cache=True)
def law_at(C, S, i, x1, x1d, x1d_dot, mu, f2, x2, gain_scale, theta=1.0):
    return law(C[i], S[i], x1, x1d, x1d_dot, mu, f2, x2, gain_scale, theta)
