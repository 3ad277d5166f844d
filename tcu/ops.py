"""Elementwise math that works on Python floats (fast, for the 1 ms loop) and on numpy
arrays (batch sweeps over parameter variants), so the control law is written once.

``ops_for(x)`` picks the namespace from the type of a state value. The scalar namespace
avoids numpy on purpose: a numpy call on a 0-d value costs ~1 µs, a float op ~50 ns.
"""
from __future__ import annotations

import bisect
import math

import numpy as np


class ScalarOps:
    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    @staticmethod
    def clip(x, lo, hi):
        return lo if x < lo else hi if x > hi else x

    @staticmethod
    def minimum(a, b):
        return a if a < b else b

    @staticmethod
    def maximum(a, b):
        return a if a > b else b

    @staticmethod
    def abs(x):
        return -x if x < 0.0 else x

    @staticmethod
    def exp(x):
        return math.exp(x)

    @staticmethod
    def sqrt(x):
        return math.sqrt(x)

    @staticmethod
    def sign(x):
        return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0

    @staticmethod
    def logical_and(a, b):
        return bool(a) and bool(b)

    @staticmethod
    def logical_or(a, b):
        return bool(a) or bool(b)

    @staticmethod
    def logical_not(a):
        return not a

    @staticmethod
    def interp(x, xp, fp):
        """np.interp semantics (clamped at the ends) on plain sequences."""
        if x <= xp[0]:
            return fp[0]
        if x >= xp[-1]:
            return fp[-1]
        i = bisect.bisect_right(xp, x)
        x0, x1 = xp[i - 1], xp[i]
        f0, f1 = fp[i - 1], fp[i]
        return f0 + (f1 - f0) * (x - x0) / (x1 - x0)


def _clip(x, lo, hi):
    # np.clip's Python-level dispatch costs more than the work at batch array sizes
    return np.minimum(np.maximum(x, lo), hi)


class ArrayOps:
    where = staticmethod(np.where)
    clip = staticmethod(_clip)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)
    abs = staticmethod(np.abs)
    exp = staticmethod(np.exp)
    sqrt = staticmethod(np.sqrt)
    sign = staticmethod(np.sign)
    logical_and = staticmethod(np.logical_and)
    logical_or = staticmethod(np.logical_or)
    logical_not = staticmethod(np.logical_not)

    @staticmethod
    def interp(x, xp, fp):
        return np.interp(x, xp, fp)


def ops_for(x):
    return ArrayOps if isinstance(x, np.ndarray) else ScalarOps
