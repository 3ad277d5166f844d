"""Per-tick records of a node in arrays allocated before its loop starts: a tick writes one
row (no allocation, no list growth); the log is saved as .npz, one array per column."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["TickLog", "breakdown_us"]


class TickLog:
    """``capacity`` rows of float64 columns (NaN until written). ``next_row()`` hands out the
    next row to fill (a view); rows past the capacity are counted in ``lost``, not stored."""

    def __init__(self, columns: tuple[str, ...], capacity: int) -> None:
        self.columns = tuple(columns)
        self.index = {c: j for j, c in enumerate(self.columns)}
        self.data = np.full((max(int(capacity), 1), len(self.columns)), np.nan)
        self._spare = np.full(len(self.columns), np.nan)
        self.n = 0
        self.lost = 0

    def next_row(self) -> np.ndarray:
        if self.n < self.data.shape[0]:
            r = self.data[self.n]
            self.n += 1
            return r
        self.lost += 1
        return self._spare

    def last_row(self) -> np.ndarray | None:
        return self.data[self.n - 1] if self.n else None

    def column(self, name: str) -> np.ndarray:
        return self.data[:self.n, self.index[name]]

    def save(self, path: Path) -> None:
        np.savez(path, **{c: self.data[:self.n, j] for j, c in enumerate(self.columns)})


def breakdown_us(log: TickLog, parts: tuple[str, ...], within: tuple[str, ...] = ()) -> dict:
    """Where a node's time went, from its log's ``<part>_us`` columns: p50/p99/max per part
    (µs), plus ``busy``: the tick's parts and the idle-time work (``idle_us``) together, what
    the node took of each millisecond. ``within``: figures that are part of those (the codec,
    SecOC), reported alike but not added to ``busy``; one left out where the column is all 0."""
    out = {}
    cols = {p: log.column(p + "_us") for p in parts + ("idle",) if p + "_us" in log.index}
    inner = {p: log.column(p + "_us") for p in within if p + "_us" in log.index}
    inner = {p: v for p, v in inner.items() if np.nanmax(v, initial=0.0) > 0}
    for part, v in (cols | inner).items():
        v = v[np.isfinite(v)]
        if len(v):
            out[part] = {"p50": round(float(np.percentile(v, 50)), 1),
                         "p99": round(float(np.percentile(v, 99)), 1), "max": round(float(v.max()), 1)}
    if cols:
        busy = np.sum(list(cols.values()), axis=0)
        busy = busy[np.isfinite(busy)]
        if len(busy):
            out["busy"] = {"p50": round(float(np.percentile(busy, 50)), 1),
                           "p99": round(float(np.percentile(busy, 99)), 1), "max": round(float(busy.max()), 1)}
    return out
