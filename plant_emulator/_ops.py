"""Operation namespaces so the plant physics is written once (plant_emulator.physics) and
runs either on Python floats (``SCALAR``: math/bisect, fast for the 1 ms real-time loop) or
on numpy arrays of shape (N,) (``ARRAY``: batch parameter sweeps).

Both namespaces evaluate the same formulas in the same order (tables: identical segment
search and slope formula) so scalar and batch trajectories agree to rounding.
"""
from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np


class ScalarTable:
    __slots__ = ("xp", "fp", "slope", "n")

    def __init__(self, xp, fp):
        self.xp = tuple(float(v) for v in xp)
        self.fp = tuple(float(v) for v in fp)
        self.slope = tuple((self.fp[i + 1] - self.fp[i]) / (self.xp[i + 1] - self.xp[i])
                           for i in range(len(self.xp) - 1))
        self.n = len(self.xp)


class ScalarDelay:
    """Delay line of d samples (d may be 0): push(x) returns the value pushed d pushes ago."""
    __slots__ = ("buf", "d", "i")

    def __init__(self, d: int, init: float):
        self.d = int(d)
        self.buf = [float(init)] * max(self.d, 1)
        self.i = 0

    def push(self, x):
        if self.d == 0:
            return x
        i = self.i
        out = self.buf[i]
        self.buf[i] = x
        self.i = i + 1 if i + 1 < self.d else 0
        return out


def _s_interp(x, t):
    i = bisect_right(t.xp, x)
    if i <= 0:
        return t.fp[0]
    if i >= t.n:
        return t.fp[-1]
    i -= 1
    return t.fp[i] + t.slope[i] * (x - t.xp[i])


def _s_clip(x, lo, hi):
    return lo if x < lo else (hi if x > hi else x)


def _s_sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def _s_max(a, b):
    return a if a > b else b


def _s_min(a, b):
    return a if a < b else b


def _s_where(c, a, b):
    return a if c else b


class _Scalar:
    name = "scalar"
    where = staticmethod(_s_where)
    maximum = staticmethod(_s_max)
    minimum = staticmethod(_s_min)
    clip = staticmethod(_s_clip)
    sign = staticmethod(_s_sign)
    abs = staticmethod(abs)
    exp = staticmethod(math.exp)
    sqrt = staticmethod(math.sqrt)
    sin = staticmethod(math.sin)
    atan = staticmethod(math.atan)
    tanh = staticmethod(math.tanh)
    interp = staticmethod(_s_interp)

    @staticmethod
    def table(rows):
        (xp, fp), = rows
        return ScalarTable(xp, fp)

    @staticmethod
    def const(values):
        v, = values
        return float(v)

    @staticmethod
    def delay(d_list, init_list):
        d, = d_list
        init, = init_list
        return ScalarDelay(d, init)

    @staticmethod
    def pick(x, i):
        return x


class ArrayTable:
    """Per-row tables padded to a common length (padding extends the last value to the
    right with breakpoints +1, +2, ..., which changes nothing for a clamped table)."""
    __slots__ = ("xp", "fp", "slope", "k", "rows", "shared", "xp0", "fp0")

    def __init__(self, rows):
        k = max(len(xp) for xp, _ in rows)
        n = len(rows)
        xp2 = np.empty((n, k))
        fp2 = np.empty((n, k))
        for r, (xp, fp) in enumerate(rows):
            m = len(xp)
            xp2[r, :m] = xp
            fp2[r, :m] = fp
            xp2[r, m:] = xp[-1] + np.arange(1, k - m + 1)
            fp2[r, m:] = fp[-1]
        self.xp, self.fp = xp2, fp2
        self.slope = (fp2[:, 1:] - fp2[:, :-1]) / (xp2[:, 1:] - xp2[:, :-1])
        self.k = k
        self.rows = np.arange(n)
        # Variants usually share their tables (sweeps scale parameters): then one
        # np.interp does it, several times faster than the per-row search.
        self.shared = bool((xp2 == xp2[0]).all() and (fp2 == fp2[0]).all())
        self.xp0, self.fp0 = xp2[0].copy(), fp2[0].copy()

    def select(self, keep) -> "ArrayTable":
        """The rows at indices ``keep``."""
        t = ArrayTable.__new__(ArrayTable)
        t.xp, t.fp, t.slope, t.k = self.xp[keep], self.fp[keep], self.slope[keep], self.k
        t.rows, t.shared, t.xp0, t.fp0 = np.arange(len(keep)), self.shared, self.xp0, self.fp0
        return t


class ArrayDelay:
    __slots__ = ("buf", "d", "w", "L", "rows")

    def __init__(self, d_list, init_list):
        self.d = np.asarray(d_list, dtype=np.int64)
        self.L = int(self.d.max()) + 1
        self.buf = np.repeat(np.asarray(init_list, dtype=float)[:, None], self.L, axis=1)
        self.w = 0
        self.rows = np.arange(len(self.d))

    def select(self, keep) -> "ArrayDelay":
        """The lines at indices ``keep``, with what they hold."""
        dl = ArrayDelay.__new__(ArrayDelay)
        dl.d, dl.buf, dl.w, dl.L, dl.rows = self.d[keep], self.buf[keep], self.w, self.L, np.arange(len(keep))
        return dl

    def push(self, x):
        self.buf[:, self.w] = x
        out = self.buf[self.rows, (self.w - self.d) % self.L]
        self.w = (self.w + 1) % self.L
        return out


def _a_interp(x, t):
    if t.shared:
        return np.interp(x, t.xp0, t.fp0)
    # number of breakpoints <= x, per row (same as bisect_right)
    cnt = (t.xp <= x[:, None]).sum(axis=1)
    i = np.clip(cnt - 1, 0, t.k - 2)
    r = t.rows
    y = t.fp[r, i] + t.slope[r, i] * (x - t.xp[r, i])
    y = np.where(cnt <= 0, t.fp[:, 0], y)
    return np.where(cnt >= t.k, t.fp[:, -1], y)


def _a_clip(x, lo, hi):
    # np.clip's Python-level dispatch costs more than the work at these array sizes
    return np.minimum(np.maximum(x, lo), hi)


class _Array:
    name = "array"
    where = staticmethod(np.where)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    clip = staticmethod(_a_clip)
    sign = staticmethod(np.sign)
    abs = staticmethod(np.abs)
    exp = staticmethod(np.exp)
    sqrt = staticmethod(np.sqrt)
    sin = staticmethod(np.sin)
    atan = staticmethod(np.arctan)
    tanh = staticmethod(np.tanh)
    interp = staticmethod(_a_interp)

    @staticmethod
    def table(rows):
        return ArrayTable(rows)

    @staticmethod
    def const(values):
        return np.asarray(values, dtype=float)

    @staticmethod
    def delay(d_list, init_list):
        return ArrayDelay(d_list, init_list)

    @staticmethod
    def pick(x, i):
        return x[i]


SCALAR = _Scalar()
ARRAY = _Array()
