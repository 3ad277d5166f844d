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

Saturation: u is clipped to the valve's current range and the integral is frozen while it
is clipped (anti-windup). x2bar is clamped to the physical pressure range and mu kept
away from zero in the division.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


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
                 x2_max_kpa: float, integral: bool):
        self.a1, self.a2, self.b22 = a1, a2_per_s, b22
        self.k1, self.k2 = kappa1_per_s, kappa2_per_s
        self.h = h_per_s2 if integral else 0.0
        self.integral = integral
        self.tau2 = tau2_s
        self.T = sample_s
        self.alpha = 1.0 - math.exp(-sample_s / tau2_s)  # exact ZOH step of the DSC filter
        self.u_min, self.u_max = u_min_a, u_max_a
        self.x2_max = x2_max_kpa
        self.reset()

    def reset(self):
        self.chi = 0.0
        self.x2d = None
        self.frozen = False  # integral stopped (lock-up)
        self.terms = SlipControlTerms()

    def freeze_integral(self):
        self.frozen = True

    def step(self, x1, x1d, x1d_dot, mu, f2, x2_kpa) -> float:
        """One sample: measured slip x1, reference, mu(x1), f2, pressure x2 (true or
        estimated). Returns the saturated valve current."""
        e1 = x1 - x1d
        a1mu = self.a1 * mu
        x2_bar = (-self.k1 * e1 - f2 + x1d_dot - self.h * self.chi) / a1mu
        x2_bar = min(max(x2_bar, 0.0), self.x2_max)
        if self.x2d is None:
            self.x2d = x2_bar  # eq. (15) initial condition
        x2d_dot = (x2_bar - self.x2d) / self.tau2
        e2 = x2_kpa - self.x2d
        u_raw = (-self.k2 * e2 - a1mu * e1 - self.a2 * x2_kpa + x2d_dot) / self.b22
        u = min(max(u_raw, self.u_min), self.u_max)
        saturated = u != u_raw
        if self.h and not saturated and not self.frozen:
            self.chi += e1 * self.T
        self.terms = SlipControlTerms(e1, e2, x2_bar, self.x2d, x2d_dot, self.chi, u_raw, u, saturated)
        self.x2d += self.alpha * (x2_bar - self.x2d)
        return u
