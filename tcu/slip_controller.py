"""Backstepping clutch-slip controller with dynamic-surface filter and integral action.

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
signs of the a2 x2 and x2d' terms; the law above is (14) with x2d taken from (26), which
is what the Lyapunov argument gives. h = 0 is the controller without integral action.

Works on floats (the 1 ms loop) and on numpy arrays of variants (batch sweeps): ``active``
says which variants are in the inertia phase; only those advance their state.

Saturation: u is clipped to the valve's current range and the integral is frozen while it
is clipped (anti-windup). x2bar is clamped to the physical pressure range and mu kept
away from zero in the division.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .ops import ops_for


@dataclass
class SlipControlTerms:
    """Everything one step computed, for logging (opendbc pid.py style)."""

    e1: float = 0.0
    e2: float = 0.0
    x2_bar_kpa: float = 0.0
    x2d_kpa: float = 0.0
    x2d_dot_kpa_s: float = 0.0
    chi: float = 0.0
    u_raw_a: float = 0.0
    u_a: float = 0.0
    saturated: bool = False


class SlipController:
    def __init__(self, *, a1: float, a2_per_s: float, b22: float, kappa1_per_s: float, kappa2_per_s: float,
                 h_per_s2: float, tau2_s: float, sample_s: float, u_min_a: float, u_max_a: float,
                 x2_max_kpa: float, integral: bool, zero=0.0):
        self.a1, self.a2, self.b22 = a1, a2_per_s, b22
        self.k1, self.k2 = kappa1_per_s, kappa2_per_s
        self.h = h_per_s2 if integral else 0.0
        self.integral = integral
        self.tau2 = tau2_s
        self.T = sample_s
        self.alpha = 1.0 - math.exp(-sample_s / tau2_s)  # exact ZOH step of the DSC filter
        self.u_min, self.u_max = u_min_a, u_max_a
        self.x2_max = x2_max_kpa
        self._zero = zero  # 0.0, or a zero array for N variants
        self.chi = zero + 0.0
        self.x2d = zero + 0.0
        self.initialized = zero != zero  # False (or all-False): x2d not yet set (eq. 15)
        self.frozen = zero != zero  # integral stopped (lock-up)
        self.terms = SlipControlTerms()

    def reset(self, where=True):
        """Integral and DSC filter back to their start (at the inertia-phase start)."""
        xp = ops_for(self._zero)
        self.chi = xp.where(where, 0.0, self.chi)
        self.initialized = xp.logical_and(self.initialized, xp.logical_not(where))
        self.frozen = xp.logical_and(self.frozen, xp.logical_not(where))

    def freeze_integral(self, where=True):
        self.frozen = ops_for(self._zero).logical_or(self.frozen, where)

    def step(self, x1, x1d, x1d_dot, mu, f2, x2_kpa, active=True, gain_scale=1.0):
        """One sample: measured slip x1, reference, mu(x1), f2, pressure x2 (true or
        estimated). Returns the saturated valve current; state advances where active.
        gain_scale s < 1 detunes the pressure loop: kappa2 times s."""
        xp = ops_for(self._zero)
        k2 = self.k2 * gain_scale
        e1 = x1 - x1d
        a1mu = self.a1 * mu
        x2_bar = xp.clip((-self.k1 * e1 - f2 + x1d_dot - self.h * self.chi) / a1mu, 0.0, self.x2_max)
        x2d = xp.where(self.initialized, self.x2d, x2_bar)  # eq. (15) initial condition
        x2d_dot = (x2_bar - x2d) / self.tau2
        e2 = x2_kpa - x2d
        u_raw = (-k2 * e2 - a1mu * e1 - self.a2 * x2_kpa + x2d_dot) / self.b22
        u = xp.clip(u_raw, self.u_min, self.u_max)
        saturated = u != u_raw
        if self.h:
            run = xp.logical_and(active, xp.logical_not(xp.logical_or(saturated, self.frozen)))
            self.chi = xp.where(run, self.chi + e1 * self.T, self.chi)
        self.terms = SlipControlTerms(e1, e2, x2_bar, x2d, x2d_dot, self.chi, u_raw, u, saturated)
        self.x2d = xp.where(active, x2d + self.alpha * (x2_bar - x2d), self.x2d)
        self.initialized = xp.logical_or(self.initialized, active)
        return u
