"""Reduced-order clutch-B pressure observer, paper eq. (5), discretized for the 1 ms sample
(compiled; state in the TCU state record, tcu.core).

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
z' = A22 z + B2 u (L = 0), also integrated exactly. ``s.engaged`` switches to eq. (5).
"""
from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def g1_g2(c, mu):
    """G(y) of eq. (4), per kPa."""
    return c.c13 * mu * c.rna_b * 1000.0, (c.c13 - c.c23) * mu * c.rna_b * 1000.0


@njit(cache=True, inline="always")
def f1_f2(c, mu, tt, tl):
    """F(y) of eq. (4): the slip-independent accelerations of the turbine and the slip."""
    f1 = c.c11 * tt + c.c14 * tl - c.c13 * mu * c.rn_fs_b
    f2 = (c.c11 - c.c21) * tt + (c.c14 - c.c24) * tl - (c.c13 - c.c23) * mu * c.rn_fs_b
    return f1, f2


@njit(cache=True)
def update(c, s, wt, x1, mu, f1, f2, u_applied):
    """Advance one sample to the new measurement y = (w_t, slip); u_applied is the valve
    current that acted over the sample (the caller accounts for the bus delay)."""
    T = c.T
    g1, g2 = g1_g2(c, mu)
    if s.has_prev:
        p_wt, p_x1, p_f1, p_f2, p_g1, p_g2 = s.p_wt, s.p_x1, s.p_f1, s.p_f2, s.p_g1, s.p_g2
    else:
        p_wt, p_x1, p_f1, p_f2, p_g1, p_g2 = wt, x1, f1, f2, g1, g2
    s.p_wt, s.p_x1, s.p_f1, s.p_f2, s.p_g1, s.p_g2 = wt, x1, f1, f2, g1, g2
    s.has_prev = 1
    b2u = c.b2 * u_applied
    lam_ol = -c.a22
    phi_ol = math.exp(-lam_ol * T)
    if not s.engaged:
        s.z_hat = phi_ol * s.z_hat + (1.0 - phi_ol) * b2u / lam_ol
        return s.z_hat
    l1, l2 = c.l1, c.l2
    # lambda = L G - A22 held at its mean over the sample (mu varies slowly with slip)
    lg = 0.5 * ((l1 * p_g1 + l2 * p_g2) + (l1 * g1 + l2 * g2))
    lam = lg - c.a22
    ly_prev = l1 * p_wt + l2 * p_x1
    ly_cur = l1 * wt + l2 * x1
    r_prev = -lam * ly_prev + b2u - (l1 * p_f1 + l2 * p_f2)
    r_cur = -lam * ly_cur + b2u - (l1 * f1 + l2 * f2)
    eta = s.z_hat - ly_prev
    phi = math.exp(-lam * T)
    slope = (r_cur - r_prev) / T
    eta = phi * eta + r_prev * (1.0 - phi) / lam + slope * (T / lam - (1.0 - phi) / (lam * lam))
    s.z_hat = eta + ly_cur
    return s.z_hat


@njit(cache=True)
def update_at(C, S, i, wt, x1, mu, tt, tl, u_applied):
    """update() for variant i of the arrays (for tests and tools)."""
    f1, f2 = f1_f2(C[i], mu, tt, tl)
    return update(C[i], S[i], wt, x1, mu, f1, f2, u_applied)
