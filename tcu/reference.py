"""No-lurch slip reference for the inertia phase: a cubic from the slip x0 and slip rate
v0 at the phase start to zero slip with zero slope after ``duration_s`` (paper Fig. 2).

    x(s) = x0 + v0 s + c2 s^2 + c3 s^3,  x(T) = 0, x'(T) = 0
    c2 = -(3 x0 + 2 v0 T) / T^2,  c3 = (2 x0 + v0 T) / T^3
Zero slope at the end is the no-lurch condition: the clutch locks with no step in the
slip acceleration. Past T the reference stays at zero.
"""
from __future__ import annotations

from .ops import ops_for


class SlipReference:
    def __init__(self, duration_s: float, zero=0.0):
        self.T = duration_s
        self.x0 = self.v0 = self.c2 = self.c3 = zero + 0.0

    def start(self, x0, v0, where=True):
        """Start the cubic from slip x0 and slip rate v0 (where ``where``, for variants)."""
        T = self.T
        xp = ops_for(self.x0)
        c2 = -(3.0 * x0 + 2.0 * v0 * T) / (T * T)
        c3 = (2.0 * x0 + v0 * T) / (T * T * T)
        self.x0, self.v0 = xp.where(where, x0, self.x0), xp.where(where, v0, self.v0)
        self.c2, self.c3 = xp.where(where, c2, self.c2), xp.where(where, c3, self.c3)

    def evaluate(self, s):
        """(x_ref, x_ref', x_ref'') at s seconds into the inertia phase."""
        xp = ops_for(s)
        sc = xp.clip(s, 0.0, self.T)
        x = self.x0 + sc * (self.v0 + sc * (self.c2 + sc * self.c3))
        dx = self.v0 + sc * (2.0 * self.c2 + 3.0 * self.c3 * sc)
        ddx = 2.0 * self.c2 + 6.0 * self.c3 * sc
        done = s >= self.T
        return xp.where(done, 0.0, x), xp.where(done, 0.0, dx), xp.where(done, 0.0, ddx)
