"""Reduced-order clutch-B pressure observer, paper eq. (5), discretized for the 1 ms sample.

    eta_hat' = (A22 - L G(y)) (eta_hat + L y) + B2 u - L F(y),   z_hat = eta_hat + L y

With the paper's L = (-1607, -2689) the error pole A22 - L G is about -4.3e4 1/s, i.e.
lambda*T ~ 43 at T = 1 ms: forward Euler would diverge (|1 - lambda T| = 42), and holding y
constant over the sample (plain zero-order hold) loses the L dy/dt information the
observer lives on, giving an estimate that is off by L*(y_k+1 - y_k). So we integrate the
linear-in-eta dynamics exactly over the sample with y taken as *linear* between the two
samples (first-order hold), lambda and the input u held:

    eta_{k+1} = phi eta_k + r_k (1-phi)/lambda + b (T/lambda - (1-phi)/lambda^2)

where r(t) = a + b t is the forcing (A22 - L G) L y + B2 u - L F with y interpolated,
phi = exp(-lambda T). This is exact for the stated interpolation, unconditionally stable
for any lambda > 0, and reduces to the quasi-static estimate when lambda T >> 1.

Outside the inertia phase the design model does not hold (brake A carries torque, clutch
B may be below its kiss point), so the estimate there is the open-loop valve model
z' = A22 z + B2 u (L = 0), also integrated exactly. ``engage()`` switches to eq. (5).
"""
from __future__ import annotations

import math

from .design_model import DesignModel
from .ops import ScalarOps, ops_for


class PressureObserver:
    def __init__(self, model: DesignModel, l1: float, l2: float, sample_s: float, z0_kpa=0.0):
        self.m = model
        self.l1, self.l2 = l1, l2
        self.T = sample_s
        self.z_hat_kpa = z0_kpa + 0.0
        self.engaged = z0_kpa != z0_kpa  # False, or all-False for N variants (z0 array)
        self._y_prev = None  # (x1, x2, f1, f2, g1, g2) at the previous sample

    def reset(self, z0_kpa, where=True):
        """Back to the open-loop valve model from z0 (where ``where``)."""
        xp = ops_for(self.z_hat_kpa)
        self.z_hat_kpa = xp.where(where, z0_kpa, self.z_hat_kpa)
        self.engaged = xp.logical_and(self.engaged, xp.logical_not(where))

    def engage(self, where=True):
        self.engaged = ops_for(self.z_hat_kpa).logical_or(self.engaged, where)

    def update(self, turbine_speed_rad_s, slip_rad_s, mu, turbine_torque_nm, load_torque_nm, u_applied_a):
        """Advance one sample to the new measurement y_{k+1}; u_applied_a is the valve
        current that acted over the sample (the caller accounts for the bus delay)."""
        m, T = self.m, self.T
        f1, f2 = m.f1_f2(slip_rad_s, mu, turbine_torque_nm, load_torque_nm)
        g1, g2 = m.g1_g2(mu)
        cur = (turbine_speed_rad_s, slip_rad_s, f1, f2, g1, g2)
        prev = self._y_prev if self._y_prev is not None else cur
        self._y_prev = cur
        b2u = m.b2_kpa_per_a_s * u_applied_a
        xp = ops_for(self.z_hat_kpa)

        lam_ol = -m.a22_per_s
        phi_ol = math.exp(-lam_ol * T)
        z_open = phi_ol * self.z_hat_kpa + (1.0 - phi_ol) * b2u / lam_ol
        if xp is ScalarOps and not self.engaged:
            self.z_hat_kpa = z_open
            return z_open

        l1, l2 = self.l1, self.l2
        # lambda = L G - A22 held at its mean over the sample (mu varies slowly with slip).
        lg = 0.5 * ((l1 * prev[4] + l2 * prev[5]) + (l1 * g1 + l2 * g2))
        lam = lg - m.a22_per_s
        ly_prev = l1 * prev[0] + l2 * prev[1]
        ly_cur = l1 * cur[0] + l2 * cur[1]
        r_prev = -lam * ly_prev + b2u - (l1 * prev[2] + l2 * prev[3])
        r_cur = -lam * ly_cur + b2u - (l1 * f1 + l2 * f2)
        eta = self.z_hat_kpa - ly_prev
        phi = xp.exp(-lam * T)
        slope = (r_cur - r_prev) / T
        eta = phi * eta + r_prev * (1.0 - phi) / lam + slope * (T / lam - (1.0 - phi) / (lam * lam))
        self.z_hat_kpa = xp.where(self.engaged, eta + ly_cur, z_open)
        return self.z_hat_kpa
