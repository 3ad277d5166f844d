"""Recorder process: every frame on the bus into a candump ``-L`` journal (python-can's
CanutilsLogWriter), flushed every batch, optionally in parts (``--rotate``), plus per-ID
counts as JSON. The other trace formats (``--trace-format mf4|blf|asc``, with or without
``log``) are made from the journal when a part closes (below): python-can's
MF4Writer writes its file only on close, so a recorder killed mid-run would lose an MF4
written directly; killed, it leaves the journal, which the launcher converts.

Timestamps: ``wall`` keeps the bus receive timestamps (epoch seconds, as candump); ``virtual``
(lockstep runs) writes the plant's simulation time: each frame carrying SimTime (PLANT_Time,
or PLANT_Truth in fd-secoc) sets the time to it and every frame after it, up to the next, gets +1 µs
(a SimTime earlier than the last one is not the plant's, dbc.messages.simtime_goes_on: it sets
nothing, so a spoofed one cannot move the trace back in time);
where SimTime is decimated (classic-500k) a PLANT_Speeds frame with no SimTime before it since
the last one advances the time by a step (the plant sends speeds every step) so that the order
survives sorting by time. Stops on SIGINT/SIGTERM, drains what is queued, flushes and closes.

    python -m hil_scripts.nodes.recorder --out trace.log [--timestamps wall|virtual]
        [--trace-format log,mf4,blf,asc] [--rotate SIZE|DURATION] [bus options]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path

import can
import numpy as np
from can.io.logger import BaseRotatingLogger

from dbc.bus import add_bus_arguments, open_bus
from dbc.messages import carrier, simtime_goes_on
from dbc.profiles import add_profile_argument, get_profile
from dbc.node.hardening import allowed_cpu, enlarge_receive_buffer, harden
from dbc.node.polling import Drain
from dbc.node.shell import StopFlag, run_node

from hil_scripts.trace.reader import Damage, iter_candump

PROG = "recorder"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True,
                   help="candump -L journal to write (its name, less .log, names every part and format)")
    p.add_argument("--counts", type=Path, help="write frame counts per message here (.json)")
    p.add_argument("--timestamps", choices=("wall", "virtual"), default="wall")
    p.add_argument("--label", default="vcan0", help="interface name written in the log (default vcan0)")
    p.add_argument("--trace-format", type=parse_formats, default=("log",), metavar="FMT[,FMT]",
                   help="trace formats to keep: log (candump -L, the default), mf4, blf, asc, or several")
    p.add_argument("--rotate", type=parse_rotate, metavar="SIZE|DURATION",
                   help="one file per part, e.g. 50MB or 10min (of the frames' timestamps): NAME_0001.log, ...")
    p.add_argument("--ready-file", type=Path, help="create this file once the bus is open")
    p.add_argument("--rt", action="store_true", help="request SCHED_FIFO 50 (below the TCU and plant)")
    p.add_argument("--beside-realtime", action="store_true",
                   help="pin to the plant's CPU, off the TCU's, at nice 10 (tcu-hil run's realtime runs)")
    p.add_argument("--batch-s", type=float, default=0.0,
                   help="read the queue every this many seconds instead of on each frame (0: on each frame)")
    p.add_argument("--debug", action="store_true")
    add_profile_argument(p)
    add_bus_arguments(p)
    return p


class VirtualClock:
    def __init__(self, db) -> None:
        msg = db.get_message_by_name(carrier("SimTime", db))
        self.time_id, self.msg = msg.frame_id, msg
        self.speeds_id = db.get_message_by_name("PLANT_Speeds").frame_id
        self.decimated = (msg.cycle_time or 1) > 1
        self.period_s = (msg.cycle_time or 1) / 1000.0
        self.base, self.j, self.fresh = 0.0, 0, False
        self.last_sim: float | None = None

    def stamp(self, frame: can.Message) -> float:
        if frame.arbitration_id == self.time_id and not frame.is_extended_id and len(frame.data) == self.msg.length:
            try:
                st = float(self.msg.decode(bytes(frame.data))["SimTime"])
                if simtime_goes_on(st, self.last_sim, self.period_s):
                    self.base, self.j, self.last_sim = st, 0, st
                    self.fresh = True
            except Exception:  # a bad frame must not stop the recording
                pass
        elif self.decimated and frame.arbitration_id == self.speeds_id and not frame.is_extended_id:
            if not self.fresh:
                self.base, self.j = round(self.base + 0.001, 6), 0
            self.fresh = False
        ts = self.base + self.j * 1e-6
        self.j += 1
        return ts


# --- formats and parts ----------------------------------------------------------------
FORMATS = ("log", "mf4", "blf", "asc")
_SIZE = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "kib": 2**10, "m": 10**6, "mb": 10**6, "mib": 2**20,
         "g": 10**9, "gb": 10**9, "gib": 2**30}
_DURATION = {"ms": 1e-3, "s": 1.0, "min": 60.0, "h": 3600.0}


def parse_formats(text: str) -> tuple[str, ...]:
    """``log,mf4`` -> ("log", "mf4"), in FORMATS order; one-line error naming a bad one."""
    given = [f.strip().lower() for f in str(text).split(",") if f.strip()]
    bad = [f for f in given if f not in FORMATS]
    if bad or not given:
        raise argparse.ArgumentTypeError(f"trace format {bad[0] if bad else text!r}: expected one or more of "
                                         f"{', '.join(FORMATS)} (comma-separated)")
    return tuple(f for f in FORMATS if f in given)


def parse_rotate(text: str) -> tuple[int, float]:
    """``50MB`` -> (50_000_000, 0.0); ``10min`` -> (0, 600.0): a part's size or duration."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(text))
    unit = m.group(2).lower() if m else None
    if m and unit in _DURATION and float(m.group(1)) > 0:
        return 0, float(m.group(1)) * _DURATION[unit]
    if m and unit in _SIZE and unit and float(m.group(1)) * _SIZE[unit] >= 4096:
        return int(float(m.group(1)) * _SIZE[unit]), 0.0
    raise argparse.ArgumentTypeError(f"--rotate {text!r}: expected a part size of at least 4 kB (e.g. 50MB, 512kB, "
                                     "1GiB) or a duration (e.g. 10min, 60s, 1h, 500ms)")


def part_name(base: Path, index: int | None, fmt: str = "log") -> Path:
    """trace.log -> trace.mf4 (index None: not rotated), trace_0003.mf4 (part 3)."""
    stem = base.name[:-len(".log")] if base.name.endswith(".log") else base.name
    return base.with_name(f"{stem}.{fmt}" if index is None else f"{stem}_{index:04d}.{fmt}")


def journal_parts(base: Path) -> list[Path]:
    """The journal files a recorder left at ``base`` (trace.log, or its parts in order)."""
    parts = sorted(base.parent.glob(part_name(base, None).stem + "_[0-9][0-9][0-9][0-9].log"))
    return parts if parts else [base] if base.exists() else []


class PartLogger(BaseRotatingLogger):
    """The candump -L journal, in parts when ``rotate`` = (max_bytes, max_s) says so: python-can's
    rotating logger (as SizedRotatingLogger, which rotates on size only and names parts by
    date), with parts named in order and written in place (a killed recorder leaves
    trace_0001.log, trace_0002.log, ..., never a part under a temporary name). By duration,
    part k holds the frames stamped [t0 + (k-1) D, t0 + k D), t0 the first frame's time.
    Every frame goes to exactly one part. ``on_close(path)`` is called for each closed part."""

    _supported_formats = {".log"}

    def __init__(self, base: Path, rotate: tuple[int, float] | None, on_close=None, **writer_kwargs) -> None:
        super().__init__(**writer_kwargs)
        self.base, (self.max_bytes, self.max_s) = Path(base), rotate or (0, 0.0)
        self.rotating = bool(self.max_bytes or self.max_s)
        self.on_close = on_close or (lambda path: None)
        self.index, self.t0, self.slot = 1, None, 0
        self.path = part_name(self.base, 1) if self.rotating else self.base
        self._writer = self._get_new_writer(self.path)

    @property
    def writer(self):
        return self._writer

    def should_rollover(self, msg: can.Message) -> bool:
        if self.max_s:
            if self.t0 is None:
                self.t0 = msg.timestamp
            slot = int((msg.timestamp - self.t0) // self.max_s)
            if slot > self.slot:
                self.slot = slot
                return True
        return bool(self.max_bytes) and self._writer.file_size() >= self.max_bytes

    def do_rollover(self) -> None:
        self._writer.stop()
        self.on_close(self.path)
        self.index += 1
        self.path = part_name(self.base, self.index)
        self._writer = self._get_new_writer(self.path)

    def flush(self) -> None:
        self._writer.file.flush()

    def stop(self) -> None:
        self._writer.stop()
        self.on_close(self.path)


class BusLoggingMF4Writer(can.MF4Writer):
    """python-can's MF4Writer (ASAM MDF 4 bus logging: CAN_DataFrame with the FD flags EDL, BRS,
    ESI; the DBC attached), with its data frames appended a chunk at a time: MF4Writer's
    own append per frame costs ~270 us a frame here (a 12 s run's 90k frames: 25 s), a chunk
    ~7 us. Its start time is the first frame's whole second, so that each timestamp's offset
    from it, and back, is exact (a lockstep trace's virtual time starts at 0)."""

    CHUNK = 65536

    def __init__(self, file, database=None, **kwargs) -> None:
        super().__init__(file, database=database, **kwargs)
        self._rows: list[can.Message] = []
        self._started = False

    def on_message_received(self, msg: can.Message) -> None:
        if not self._started:
            self._started = True
            start = math.floor(msg.timestamp or 0.0)
            self._start_time = self.last_timestamp = float(start)
            self._mdf.header.start_time = datetime.fromtimestamp(start, timezone.utc)
        if msg.is_remote_frame or msg.is_error_frame:
            super().on_message_received(msg)  # rare: MF4Writer's own path
            return
        self._rows.append(msg)
        if len(self._rows) >= self.CHUNK:
            self._append_rows()

    def _append_rows(self) -> None:
        from can.io.mf4 import STD_DTYPE
        from can.util import channel2int, len2dlc
        rows, self._rows = self._rows, []
        s, ts = np.zeros(len(rows), dtype=STD_DTYPE), np.empty(len(rows))
        for i, m in enumerate(rows):
            if m.timestamp is not None:
                self.last_timestamp = max(self.last_timestamp, m.timestamp)
            ts[i] = self.last_timestamp if m.timestamp is None else m.timestamp
            ch = channel2int(m.channel)
            r = s[i]
            if ch is not None:
                r["CAN_DataFrame.BusChannel"] = ch
            r["CAN_DataFrame.ID"], r["CAN_DataFrame.IDE"] = m.arbitration_id, int(m.is_extended_id)
            r["CAN_DataFrame.Dir"] = 0 if m.is_rx else 1
            r["CAN_DataFrame.DataLength"] = len(m.data)
            r["CAN_DataFrame.DataBytes"][:len(m.data)] = np.frombuffer(bytes(m.data), np.uint8)
            if m.is_fd:
                r["CAN_DataFrame.DLC"], r["CAN_DataFrame.EDL"] = len2dlc(m.dlc), 1
                r["CAN_DataFrame.ESI"], r["CAN_DataFrame.BRS"] = int(m.error_state_indicator), int(m.bitrate_switch)
            else:
                r["CAN_DataFrame.DLC"] = m.dlc
        self._mdf.extend(0, [(ts - self._start_time, None), (s, None)])

    def stop(self) -> None:
        if self._rows:
            self._append_rows()
        super().stop()


def _writer(fmt: str, path: Path, dbc: Path):
    if fmt == "mf4":
        return BusLoggingMF4Writer(path, database=dbc)
    return {"blf": can.BLFWriter, "asc": can.ASCWriter, "log": can.CanutilsLogWriter}[fmt](path)


def convert_part(part: Path, formats: tuple[str, ...], dbc: Path) -> list[Path]:
    """One journal part into each of ``formats`` (the part itself is the log: removed when
    ``log`` is not asked for). Each file is written under a temporary name and renamed when
    complete; one already there is kept (so this can run again after a killed recorder)."""
    todo = {f: part_name(part, None, f) for f in formats if f != "log"}
    todo = {f: p for f, p in todo.items() if not p.exists()}
    tmp = {f: p.with_name(p.name + ".tmp") for f, p in todo.items()}
    if tmp:
        writers = {f: _writer(f, t, dbc) for f, t in tmp.items()}
        try:
            for msg in iter_candump(part, Damage()):  # a killed recorder's cut last line is skipped
                for w in writers.values():
                    w.on_message_received(msg)
        finally:
            for w in writers.values():
                w.stop()
        for f, t in tmp.items():
            os.replace(t, todo[f])
    if "log" not in formats:
        part.unlink()
    return [part_name(part, None, f) if f != "log" else part for f in formats]


def _worker_init() -> None:
    from dbc.node.shell import set_parent_death_signal
    import signal
    os.nice(10)  # below the recorder itself, which must keep reading the bus
    set_parent_death_signal(signal.SIGKILL)  # a killed recorder leaves its journal, not a converter


class PartConverter:
    """Makes the trace formats from the journal's parts: a part closed during the run in a
    worker process at low priority, the last one here at the stop (then waits for the worker)."""

    def __init__(self, formats: tuple[str, ...], dbc: Path) -> None:
        self.formats, self.dbc = formats, dbc
        self.outputs: list[Path] = []
        self._pool: ProcessPoolExecutor | None = None
        self._futures: list = []
        self._stopping = False

    def submit(self, part: Path) -> None:
        if self.formats == ("log",):
            self.outputs.append(part)
        elif self._stopping:
            self.outputs += convert_part(part, self.formats, self.dbc)
        else:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=_worker_init)
            self._futures.append(self._pool.submit(convert_part, part, self.formats, self.dbc))

    def finish(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            for f in self._futures:
                self.outputs += f.result()
        self.outputs.sort()

    def stopping(self) -> None:
        """From now on a closed part is converted here, not in the worker."""
        self._stopping = True


def finish_journal(base: Path, formats: tuple[str, ...], dbc: Path) -> dict[str, list[Path]]:
    """After a recorder that was killed: the formats made from what its journal holds (a part
    already converted is kept), temporary files of a killed conversion removed; returns
    trace_files()."""
    for t in base.parent.glob(part_name(base, None).stem + "*.tmp"):
        t.unlink()
    for part in journal_parts(base):
        convert_part(part, formats, dbc)
    return trace_files(base, formats)


def trace_files(base: Path, formats: tuple[str, ...]) -> dict[str, list[Path]]:
    """The trace files a recording at ``base`` left: per format (in ``formats`` order, those
    with any), the file or its parts in order."""
    stem, out = part_name(base, None).stem, {}
    for fmt in formats:
        found = sorted(base.parent.glob(f"{stem}_[0-9][0-9][0-9][0-9].{fmt}")) or \
            [p for p in [part_name(base, None, fmt)] if p.exists()]
        if found:
            out[fmt] = found
    return out


def main(argv: list[str] | None = None) -> int:
    return run_node(PROG, build_parser(), _main, argv)


def _main(args, _wrap_bus=None) -> int:
    flag = StopFlag()
    profile = get_profile(args.bus_profile)
    bus, desc = open_bus(args, profile=profile)
    # Nothing waits for the recorder: a lockstep run steps as fast as its two nodes can, ~8000
    # frames a second, and a recorder starved beside a browser and a second test worker lost
    # frames from a 4 MB buffer (in_trace < sent). 32 MB hold about 4 s of that.
    rcvbuf = enlarge_receive_buffer(bus, 32 << 20)
    if args.rt:
        harden(PROG, fifo_priority=50, lock_memory=False, dma_latency=False)
    elif args.beside_realtime:
        # Off the TCU's CPU: unpinned, the scheduler put the recorder there half the time,
        # and more with a monitor on the plant's CPU; the TCU's sends ran ~15 µs a tick slower
        # then (BENCHMARKS.md). On the plant's CPU the SCHED_FIFO plant preempts it, and at
        # nice 10 it leaves ksoftirqd (nice 0), which delivers the plant's frames when the
        # softirq budget is spent, ~90 % of the CPU when both want it.
        harden(PROG, fifo_priority=None, cpu=allowed_cpu(0), lock_memory=False, dma_latency=False)
        os.nice(10)
    print(f"{PROG}: bus {desc}; receive buffer {rcvbuf} B; writing {args.out}"
          f" ({', '.join(args.trace_format)})", file=sys.stderr, flush=True)
    db = profile.database()
    names = {m.frame_id: m.name for m in db.messages}
    counts: Counter[str] = Counter()
    clock = VirtualClock(db) if args.timestamps == "virtual" else None
    converter = PartConverter(args.trace_format, profile.dbc_path)
    writer = PartLogger(args.out, args.rotate, on_close=converter.submit, channel=args.label)
    try:
        if args.ready_file:
            args.ready_file.touch()
        def record(frame: can.Message) -> None:
            counts[names.get(frame.arbitration_id, f"0x{frame.arbitration_id:X}")] += 1
            frame.channel = None  # the log names the bus by --label
            if clock is not None:
                frame.timestamp = clock.stamp(frame)
            writer.on_message_received(frame)

        drain = Drain(bus)
        while not flag.stop:
            if args.batch_s > 0:
                # Realtime: read what has queued every batch_s instead of waking on each frame,
                # so the nodes' sends do not wake this process ~7 times a millisecond.
                time.sleep(args.batch_s)
                drain(record)
            else:
                frame = bus.recv(0.2)
                if frame is not None:
                    record(frame)
            writer.flush()  # killed, the journal loses at most this batch
        drain(record)  # what is queued after the stop request
    finally:
        bus.shutdown()
        converter.stopping()
        writer.stop()  # the last part closes: converted here, while the worker finishes the others
        converter.finish()
        if args.counts:
            args.counts.write_text(json.dumps(dict(sorted(counts.items())), indent=2) + "\n")
    print(f"{PROG}: {sum(counts.values())} frames written to {', '.join(p.name for p in converter.outputs)}",
          file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
