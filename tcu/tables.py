"""Lookup tables as calibration data: breakpoints + values, linear between, clamped beyond.

The controller uses the tables in their original form (the paper's point): no fitted
polynomials, the same breakpoints the calibration file holds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np



@dataclass(frozen=True)
class Table1D:
    x: tuple[float, ...]
    y: tuple[float, ...]
    name: str = "table"

    def __post_init__(self):
        if len(self.x) != len(self.y):
            raise ValueError(f"table {self.name}: {len(self.x)} breakpoints but {len(self.y)} values")
        if len(self.x) < 2:
            raise ValueError(f"table {self.name}: needs at least 2 breakpoints, got {len(self.x)}")
        if any(b <= a for a, b in zip(self.x, self.x[1:])):
            raise ValueError(f"table {self.name}: breakpoints must be strictly increasing, got {list(self.x)}")

    def __call__(self, u):
        """np.interp of the table (the compiled logic has its own, tcu.core._interp)."""
        return np.interp(u, self.x, self.y)
