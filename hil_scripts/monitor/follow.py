"""A candump -L journal followed as it grows, read like a bus: ``recv(0)`` gives the next
frame appended, or None when no complete line is new. ``tcu-hil run --monitor`` hands its
monitor the recorder's journal this way instead of a socket on the bus: every socket on a
udp_multicast bus costs every sender a copy of each frame in its own send (the kernel
delivers to each member there), which made the plant's send ~15 µs a tick slower at p50
with a monitor on the bus (BENCHMARKS.md). The recorder flushes the journal every 2 ms
batch, so the page lags the bus by a few milliseconds more.

Follows a rotating recorder too: ``trace.log`` if it is there, else its parts
``trace_0001.log``, ``trace_0002.log``, ... in order, each read to its end once the next one
exists (the recorder closes a part before it opens the next). A damaged line is counted
(``damage``) and skipped, as the trace reader skips it."""
from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import can

from hil_scripts.nodes.recorder import part_name
from hil_scripts.trace.reader import Damage, parse_lines

CHUNK_BYTES = 1 << 20  # read at a time: ~25 000 lines


def data_frame(line: bytes) -> can.Message | None:
    """A classic 11-bit data frame's line, ``(T) CHANNEL III#DATA [R|T]``, as python-can's
    parser reads it; None for any other line (FD, extended, remote, error, damaged), which
    goes to that parser. Several times cheaper than it on the lines a run's journal is made
    of (tests/test_monitor.py holds it to python-can's result, line by line)."""
    parts = line.split()
    if len(parts) == 4 and parts[3] in (b"R", b"T", b"r", b"t"):
        is_rx = parts[3] in (b"R", b"r")
    elif len(parts) == 3:
        is_rx = True
    else:
        return None
    stamp, channel, frame = parts[:3]
    if len(stamp) < 3 or stamp[:1] != b"(" or stamp[-1:] != b")":
        return None
    ident, sep, data = frame.partition(b"#")
    if not sep or len(ident) != 3 or len(data) > 16 or len(data) % 2 or not data.isalnum():
        return None
    try:
        t = float(stamp[1:-1])
        payload = bytearray.fromhex(data.decode("ascii"))
        ch = channel.decode("ascii")
        return can.Message(timestamp=t, arbitration_id=int(ident, 16), data=payload, is_extended_id=False,
                           is_rx=is_rx, channel=int(ch) if ch.isdigit() else ch) if math.isfinite(t) else None
    except ValueError:  # bad hex, a bad time: python-can's parser says what is wrong
        return None


class JournalFollower:
    def __init__(self, path: Path) -> None:
        self.base = Path(path)
        self.part: int | None = None  # None: not open yet; 0: the journal itself; k: part k
        self._file = None
        self._tail = b""
        self._line = 0
        self._frames: deque = deque()
        self.damage = Damage()

    def recv(self, timeout: float | None = 0):
        """The next frame appended since the last call, or None (never waits: the monitor's
        loop comes back every few milliseconds)."""
        if not self._frames:
            self._read()
        return self._frames.popleft() if self._frames else None

    def _open(self) -> bool:
        """The journal, or its first part, once the recorder has made it."""
        for part, path in ((0, self.base), (1, part_name(self.base, 1))):
            try:
                self._file = open(path, "rb")  # noqa: SIM115  (kept open: followed)
            except FileNotFoundError:
                continue
            self.part = part
            return True
        return False

    def _read(self) -> None:
        if self._file is None and not self._open():
            return
        data = self._file.read(CHUNK_BYTES)
        if not data and self.part and part_name(self.base, self.part + 1).exists():
            # this part is closed (the recorder opens the next one after): what it got since
            # the read above, its last line complete, then the next part's lines
            data = self._file.read()
            data += b"\n" if (self._tail or data) and not data.endswith(b"\n") else b""
            self._file.close()
            self.part += 1
            self._file = open(part_name(self.base, self.part), "rb")  # noqa: SIM115
            data += self._file.read(CHUNK_BYTES)
        if not data:
            return
        lines = (self._tail + data).split(b"\n")
        self._tail = lines.pop()  # the line being written: complete at a later read
        numbered = []
        for raw in lines:
            self._line += 1
            frame = data_frame(raw)
            if frame is not None:
                if numbered:  # keep the order: the lines before go first
                    self._frames.extend(parse_lines(numbered, self.damage))
                    numbered = []
                self._frames.append(frame)
            else:
                numbered.append((self._line, raw.decode("ascii", "replace")))
        self._frames.extend(parse_lines(numbered, self.damage))

    def shutdown(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
