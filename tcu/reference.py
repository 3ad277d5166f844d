"""No-lurch slip reference for the inertia phase: a cubic from the slip x0 and slip rate
v0 at the phase start to zero slip with zero slope after a duration T (paper Fig. 2): the
calibration's ``c.ref_duration`` for the power-on shifts, the schedule's ``c.po_ref_T`` for the
power-off upshift. Compiled; its coefficients and T live in the TCU state record (tcu.core).

    x(s) = x0 + v0 s + c2 s^2 + c3 s^3,  x(T) = 0, x'(T) = 0
    c2 = -(3 x0 + 2 v0 T) / T^2,  c3 = (2 x0 + v0 T) / T^3
Zero slope at the end is the no-lurch condition: the clutch locks with no step in the
slip acceleration. Past T the reference stays at zero.
"""
from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


@njit(cache=True)
def start(c, s, x0, v0, T):
    """Start the cubic from slip x0 and slip rate v0, to zero after T seconds."""
    s.ref_T = T
    s.x0, s.v0 = x0, v0
    s.c2 = -(3.0 * x0 + 2.0 * v0 * T) / (T * T)
    s.c3 = (2.0 * x0 + v0 * T) / (T * T * T)


@njit(cache=True)
def evaluate(c, s, t_in):
    """(x_ref, x_ref', x_ref'') at t_in seconds into the inertia phase (zeros past its end)."""
    T = s.ref_T
    sc = _clip(t_in, 0.0, T)
    x = s.x0 + sc * (s.v0 + sc * (s.c2 + sc * s.c3))
    dx = s.v0 + sc * (2.0 * s.c2 + 3.0 * s.c3 * sc)
    ddx = 2.0 * s.c2 + 6.0 * s.c3 * sc
    if t_in >= T:
        return 0.0, 0.0, 0.0
    return x, dx, ddx


@njit(cache=True)
def start_at(C, S, i, x0, v0, T):
    start(C[i], S[i], x0, v0, T)


@njit(cache=True)
def evaluate_at(C, S, i, t_in):
    return evaluate(C[i], S[i], t_in)
