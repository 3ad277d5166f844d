"""Read a CAN trace file: every frame, and what was damaged.

Formats: candump ``-L`` logs (``.log``: ours, can-utils' ``candump -L``, python-can's logger)
are read line by line here with python-can's own parser (``CanutilsLogReader`` on one line at
a time), so that a damaged line (garbage, bad hex, cut mid-line) is counted and skipped
instead of ending the read. Every other format python-can reads (``.asc``, ``.blf``, ``.trc``,
``.csv``, ``.mf4``, ... and ``.gz`` of the text ones) goes through ``can.LogReader``; if that
reader raises part-way, the frames read so far are kept and the error is reported. This is
the one trace reader of the tooling: review, replay and faults_seen all read through it.
"""
from __future__ import annotations

import gzip
import io
import math
import string
from dataclasses import dataclass, field
from pathlib import Path

import can



GAP_PERIODS = 3
CANDUMP_SUFFIXES = (".log", ".candump")
_HEX = frozenset(string.hexdigits)
_MAX_BAD_LINES_LISTED = 20
_BATCH = 1024  # lines parsed at a time


class TraceError(ValueError):
    """A file that cannot be reviewed at all (missing, not a trace, unknown format): one line."""


@dataclass
class Damage:
    bad_lines: int = 0
    examples: list[dict] = field(default_factory=list)  # {"line": n, "reason": ..., "text": ...}
    reader_error: str | None = None  # a non-line reader stopped here
    truncated_last_line: bool = False

    def add(self, line_no: int, reason: str, text: str) -> None:
        self.bad_lines += 1
        if len(self.examples) < _MAX_BAD_LINES_LISTED:
            self.examples.append({"line": line_no, "reason": reason, "text": text[:80]})

    @property
    def damaged(self) -> bool:
        return bool(self.bad_lines or self.reader_error or self.truncated_last_line)

    def as_dict(self) -> dict:
        return {"damaged": self.damaged, "bad_lines": self.bad_lines, "bad_line_examples": self.examples,
                "truncated_last_line": self.truncated_last_line, "reader_error": self.reader_error}


@dataclass
class Trace:
    path: Path
    format: str
    frames: list[can.Message]
    damage: Damage
    lines: int | None = None  # text lines read (candump logs)


def _suffixes(path: Path) -> tuple[str, bool]:
    suf = [s.lower() for s in path.suffixes]
    gz = bool(suf) and suf[-1] == ".gz"
    if gz:
        suf = suf[:-1]
    return (suf[-1] if suf else ""), gz


def add_trace_argument(parser) -> None:
    """The positional TRACE argument of the commands that read one (review, replay)."""
    parser.add_argument("trace", type=Path, nargs="+", metavar="TRACE",
                        help="trace file (.log candump -L, .mf4, .blf, .asc, ...; .gz of the text ones), or the "
                             "parts of a rotated one in order (trace_0001.mf4 trace_0002.mf4 ...)")


def read_trace(path: str | Path | list) -> Trace:
    """All frames of a trace file, with what was damaged. Raises TraceError (one line).
    A list of files is one trace in parts (a rotated recording: trace_0001.log, ...), in the
    order given; the damage of each part is added up."""
    if isinstance(path, (list, tuple)):
        return _read_parts([Path(p) for p in path])
    path = Path(path)
    if not path.exists():
        raise TraceError(f"trace {path}: no such file")
    if path.is_dir():
        raise TraceError(f"trace {path}: is a directory, expected a trace file")
    suffix, gz = _suffixes(path)
    if suffix in CANDUMP_SUFFIXES:
        return _read_candump(path, gz)
    return _read_python_can(path, suffix, gz)


def _open_text(path: Path, gz: bool):
    if gz:
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="replace", newline="")
    return open(path, "r", encoding="utf-8", errors="replace", newline="")


def _check_line(text: str) -> str | None:
    """Why a candump -L line that python-can would accept is still bad (or None)."""
    parts = text.split()
    if len(parts) not in (3, 4) or not (parts[0].startswith("(") and parts[0].endswith(")")):
        return "not a candump -L line"
    if "#" not in parts[2]:
        return "no ID#DATA field"
    cid, data = parts[2].split("#", 1)
    if not cid or not set(cid) <= _HEX or len(cid) not in (3, 8):
        return f"bad CAN ID {cid!r}"
    if data.startswith("#"):  # CAN FD: '##<flags><data>'
        data = data[2:]
    if data[:1].lower() == "r":
        return None
    if len(data) % 2 or not set(data) <= _HEX:
        return "bad hex data"
    if len(data) // 2 > 64:
        return "data longer than 64 bytes"
    return None


class _Lines:
    """The count of text lines an iter_candump() read so far."""
    n = 0


def iter_candump(path: Path, damage: Damage, lines: _Lines | None = None, gz: bool | None = None):
    """Each good frame of a candump -L log in order, one line at a time (a trace of hours
    never sits in memory whole); bad lines, a cut last line and a read error go to `damage`."""
    lines = lines if lines is not None else _Lines()
    gz = _suffixes(path)[1] if gz is None else gz
    try:
        f = _open_text(path, gz)
    except OSError as exc:
        raise TraceError(f"trace {path}: cannot open: {exc.strerror or exc}") from None
    last_raw = ""
    batch: list[tuple[int, str]] = []
    try:
        with f:
            for lines.n, raw in enumerate(f, 1):
                last_raw = raw
                text = _checked(lines.n, raw, damage)
                if text is None:
                    continue
                batch.append((lines.n, text))
                if len(batch) >= _BATCH:
                    yield from _parse(batch, damage)
                    batch = []
    except (OSError, EOFError, gzip.BadGzipFile) as exc:  # e.g. a truncated .gz
        damage.reader_error = f"read stopped after line {lines.n}: {exc}"
    yield from _parse(batch, damage)
    if last_raw and not last_raw.endswith(("\n", "\r")):
        damage.truncated_last_line = True


def parse_lines(numbered: list[tuple[int, str]], damage: Damage) -> list[can.Message]:
    """The good frames of candump -L lines ``(line number, text)``, a bad line counted in
    `damage`: what iter_candump does to a file, for lines that come another way (a journal
    followed as it grows, hil_scripts.monitor.follow)."""
    return _parse([(n, text) for n, raw in numbered if (text := _checked(n, raw, damage)) is not None], damage)


def _checked(n: int, raw: str, damage: Damage) -> str | None:
    """Line n stripped, if it may be a frame; None for an empty line and for a bad one
    (counted in `damage`)."""
    text = raw.strip()
    if not text:
        return None
    why = _check_line(text)
    if why is not None:
        damage.add(n, why, text)
        return None
    return text


def _parse(batch: list[tuple[int, str]], damage: Damage) -> list[can.Message]:
    """python-can's parser over checked lines, a batch at a time (one reader per line costs
    5x more); a batch it refuses is parsed again line by line, to find the bad ones."""
    if not batch:
        return []
    try:
        msgs = list(can.CanutilsLogReader(io.StringIO("\n".join(t for _, t in batch))))
        if len(msgs) == len(batch) and all(math.isfinite(m.timestamp) for m in msgs):
            return msgs
    except Exception:  # python-can's parser raises on bad lines
        pass
    good = []
    for n, text in batch:
        try:
            msgs = list(can.CanutilsLogReader(io.StringIO(text)))
        except Exception as exc:
            damage.add(n, f"unparsable ({type(exc).__name__})", text)
            continue
        if len(msgs) != 1 or not math.isfinite(msgs[0].timestamp):
            damage.add(n, "unparsable", text)
            continue
        good.append(msgs[0])
    return good


def _read_candump(path: Path, gz: bool) -> Trace:
    damage, lines = Damage(), _Lines()
    frames = list(iter_candump(path, damage, lines, gz))
    n = lines.n
    if not frames:
        if n == 0 and not damage.reader_error:
            raise TraceError(f"trace {path}: empty file")
        raise TraceError(f"trace {path}: not a candump -L trace (no CAN frame in {n} lines"
                         + (f"; {damage.reader_error}" if damage.reader_error else "") + ")")
    return Trace(path, "candump -L" + (" (gzip)" if gz else ""), frames, damage, n)


def _read_python_can(path: Path, suffix: str, gz: bool) -> Trace:
    damage = Damage()
    frames: list[can.Message] = []
    try:
        reader = can.LogReader(str(path))
    except ValueError as exc:
        raise TraceError(f"trace {path}: unknown trace format {suffix or '(no suffix)'!r} "
                         f"(python-can: {exc})") from None
    except Exception as exc:
        raise TraceError(f"trace {path}: cannot open as {suffix} trace: {exc}") from None
    try:
        for msg in reader:
            frames.append(msg)
    except Exception as exc:  # damaged file: keep what was read
        damage.reader_error = f"{type(exc).__name__} after frame {len(frames)}: {exc}"
    finally:
        try:
            reader.stop()
        except Exception:
            pass
    if not frames:
        raise TraceError(f"trace {path}: no CAN frame read as {suffix} trace"
                         + (f" ({damage.reader_error})" if damage.reader_error else ""))
    fmt = suffix.lstrip(".").upper() + (" (gzip)" if gz else "")
    return Trace(path, fmt, frames, damage)




def _read_parts(paths: list[Path]) -> Trace:
    if not paths:
        raise TraceError("trace: no file given")
    if len(paths) == 1:
        return read_trace(paths[0])
    parts = [read_trace(p) for p in paths]
    damage = Damage()
    for t in parts:
        d = t.damage
        damage.bad_lines += d.bad_lines
        damage.examples += [{**e, "file": t.path.name} for e in d.examples][:_MAX_BAD_LINES_LISTED - len(damage.examples)]
        damage.reader_error = damage.reader_error or (f"{t.path.name}: {d.reader_error}" if d.reader_error else None)
        damage.truncated_last_line |= d.truncated_last_line
    lines = sum(t.lines for t in parts) if all(t.lines is not None for t in parts) else None
    formats = sorted({t.format for t in parts})
    return Trace(paths[0], f"{'/'.join(formats)} ({len(parts)} parts)", [m for t in parts for m in t.frames], damage,
                 lines)
