"""The monitor's decimating buffer: a bus carries ~7 frames a millisecond, a strip chart of
10 s on a screen needs ~500 points (20 ms a point, 2 pixels). Samples are kept one row per bucket of `bucket_s` of the run's
time (SimTime): the row holds every signal's latest value at the bucket's last sample, and
that sample's time. A value older than its column's ``max_age_s`` at that time (its message
stopped, or the monitor lost its frames) is NaN in the row, a gap in the plot, not the last
value drawn on as if it were current. Rows live in a ring of the last `window_s`; each page
keeps a cursor and takes only the rows made since (``since``), which it streams into its plot
(Bokeh's ``ColumnDataSource.stream`` with rollover). Pure: no clock, no I/O."""
from __future__ import annotations

import math
from collections import deque


class Decimator:
    def __init__(self, columns: list[str], bucket_s: float = 0.02, window_s: float = 20.0,
                 max_age_s: dict[str, float] | None = None) -> None:
        if not bucket_s > 0 or not window_s > bucket_s:
            raise ValueError(f"decimator: expected 0 < bucket_s < window_s, got {bucket_s!r}, {window_s!r}")
        self.columns = list(columns)
        self.bucket_s = bucket_s
        self.capacity = int(math.ceil(window_s / bucket_s))
        self.latest = dict.fromkeys(self.columns, math.nan)
        self.max_age_s = {c: a for c, a in (max_age_s or {}).items() if c in self.latest}
        self.seen_s = dict.fromkeys(self.max_age_s, -math.inf)  # when each such column was last given
        self.rows: deque[tuple] = deque(maxlen=self.capacity)
        self.made = 0  # rows made so far (a page's cursor counts these)
        self._bucket: int | None = None
        self._t = math.nan

    def add(self, t_s: float, values: dict[str, float]) -> None:
        """Signals `values` (a subset of the columns) sampled at time t_s."""
        bucket = math.floor(t_s / self.bucket_s)
        if self._bucket is not None and bucket != self._bucket:
            self._close()
        self._bucket = bucket
        self._t = t_s
        self.latest.update(values)
        for c in values:
            if c in self.seen_s:
                self.seen_s[c] = t_s

    def _close(self) -> None:
        t, age, seen = self._t, self.max_age_s, self.seen_s
        self.rows.append((t, *(math.nan if c in age and t - seen[c] > age[c] else self.latest[c]
                               for c in self.columns)))
        self.made += 1

    def restart(self) -> None:
        """The run's time went back (a new run on the bus): the rows so far are another run's."""
        self.rows.clear()
        self.made += self.capacity  # every page's cursor is now behind: it clears its plot
        self._bucket, self._t = None, math.nan
        self.latest = dict.fromkeys(self.columns, math.nan)
        self.seen_s = dict.fromkeys(self.max_age_s, -math.inf)

    def since(self, cursor: int) -> tuple[dict[str, list], int, bool]:
        """Rows made after ``cursor`` as columns (``t_s`` first), the new cursor, and whether
        rows were lost in between (the page then replaces its data instead of streaming)."""
        n = self.made - cursor
        lost = n > len(self.rows)
        rows = list(self.rows)[-n:] if 0 < n <= len(self.rows) else list(self.rows) if lost else []
        cols = {"t_s": [r[0] for r in rows]}
        for i, c in enumerate(self.columns, 1):
            cols[c] = [r[i] for r in rows]
        return cols, self.made, lost
