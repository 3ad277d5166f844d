"""Drive cycles: a vehicle-speed trace over time, and optionally a grade, that the driver
model (plant_emulator.driver_model) follows. Data, not code: a CSV file with the columns
``time_s,speed_kmh`` and optionally ``grade_deg``, the way regulatory cycles are published;
lines starting with ``#`` before the header are comments (the source of the data). Between
rows the trace is linear; the cycle ends at its last row.

Shipped cycles (``plant_emulator/cycles/*.csv``, docs/drive-cycles.md) are found by name:
``load_cycle("urban")``; any other argument is a path.
"""
from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass
from pathlib import Path

CYCLES_DIR = Path(__file__).parent / "cycles"
COLUMNS = ("time_s", "speed_kmh", "grade_deg")
MAX_SPEED_KMH = 250.0
MAX_GRADE_DEG = 30.0

__all__ = ["DriveCycle", "CycleError", "load_cycle", "shipped_cycles", "CYCLES_DIR"]


class CycleError(ValueError):
    """A drive-cycle file that cannot be used; the message is one line naming the item."""


@dataclass(frozen=True)
class DriveCycle:
    name: str
    time_s: tuple[float, ...]
    speed_kmh: tuple[float, ...]
    grade_deg: tuple[float, ...] | None = None  # None: level road (or the scenario's grade)
    source: str = ""

    @property
    def duration_s(self) -> float:
        return self.time_s[-1]

    def _at(self, ys, t: float) -> float:
        ts = self.time_s
        if t <= ts[0]:
            return ys[0]
        if t >= ts[-1]:
            return ys[-1]
        j = bisect.bisect_right(ts, t)
        t0, t1 = ts[j - 1], ts[j]
        return ys[j - 1] + (ys[j] - ys[j - 1]) * (t - t0) / (t1 - t0)

    def speed_kmh_at(self, t: float) -> float:
        """The trace's speed at t (linear between rows, held beyond the ends)."""
        return self._at(self.speed_kmh, t)

    def grade_deg_at(self, t: float) -> float:
        return 0.0 if self.grade_deg is None else self._at(self.grade_deg, t)

    @property
    def distance_m(self) -> float:
        """The trace's distance (trapezoids: exact for a piecewise-linear trace)."""
        v, t = self.speed_kmh, self.time_s
        return sum(0.5 * (v[i] + v[i + 1]) * (t[i + 1] - t[i]) for i in range(len(t) - 1)) / 3.6


def shipped_cycles() -> list[str]:
    return sorted(p.stem for p in CYCLES_DIR.glob("*.csv"))


def load_cycle(name_or_path: str | Path) -> DriveCycle:
    """A shipped cycle by name, or a CSV file; CycleError (one line: the file, the line, what
    was expected and what came) for anything it cannot use."""
    text = str(name_or_path)
    path = CYCLES_DIR / f"{text}.csv" if text in shipped_cycles() else Path(text)
    try:
        raw = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CycleError(f"drive cycle {text}: no such file, and not a shipped cycle "
                         f"({', '.join(shipped_cycles())})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CycleError(f"drive cycle {path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    return parse_cycle(raw, str(path), path.stem)


def parse_cycle(raw: str, source: str, name: str) -> DriveCycle:
    lines = raw.splitlines()
    comments = []
    start = 0
    while start < len(lines) and (lines[start].startswith("#") or not lines[start].strip()):
        comments.append(lines[start].lstrip("# ").rstrip())
        start += 1
    rows = list(csv.reader(lines[start:]))
    if not rows:
        raise CycleError(f"drive cycle {source}: expected a header line 'time_s,speed_kmh[,grade_deg]', got none")
    header = [h.strip() for h in rows[0]]
    if header[:2] != ["time_s", "speed_kmh"] or header[2:] not in ([], ["grade_deg"]):
        raise CycleError(f"drive cycle {source} line {start + 1}: expected the header "
                         f"'time_s,speed_kmh[,grade_deg]', got {','.join(header)!r}")
    cols = [[] for _ in header]
    for n, row in enumerate(rows[1:], start + 2):
        if not row or not "".join(row).strip():
            continue
        if len(row) != len(header):
            raise CycleError(f"drive cycle {source} line {n}: expected {len(header)} values, got {len(row)}")
        for j, (h, cell) in enumerate(zip(header, row)):
            try:
                v = float(cell)
            except ValueError:
                v = math.nan
            lo, hi = {"time_s": (0.0, math.inf), "speed_kmh": (0.0, MAX_SPEED_KMH),
                      "grade_deg": (-MAX_GRADE_DEG, MAX_GRADE_DEG)}[h]
            if not (math.isfinite(v) and lo <= v <= hi):
                raise CycleError(f"drive cycle {source} line {n}: expected {h} a number in [{lo:g}, {hi:g}], "
                                 f"got {cell.strip()!r}")
            cols[j].append(v)
        if len(cols[0]) > 1 and not cols[0][-1] > cols[0][-2]:
            raise CycleError(f"drive cycle {source} line {n}: expected time_s above the line before's "
                             f"({cols[0][-2]:g}), got {cols[0][-1]:g}")
    if len(cols[0]) < 2:
        raise CycleError(f"drive cycle {source}: expected at least 2 rows, got {len(cols[0])}")
    if cols[0][0] != 0.0:
        raise CycleError(f"drive cycle {source} line {start + 2}: expected the first time_s 0, got {cols[0][0]:g}")
    return DriveCycle(name, tuple(cols[0]), tuple(cols[1]), tuple(cols[2]) if len(cols) == 3 else None,
                      " ".join(c for c in comments if c))
