"""Fixed-period loop on absolute deadlines, and loop statistics (issue 3).

``RtLoop.wait()`` sleeps until ~``spin_s`` before the next deadline, then spins on the
monotonic clock up to it, so the wake-up is accurate to a few µs when the OS lets us run.
Deadlines are absolute (``t0 + k * period``): lateness never accumulates. A tick whose work
ends after the next deadline is an overrun; missed deadlines are skipped (counted), never
caught up in a burst.

``harden()`` applies what the platform permits and warns once per item otherwise:
``gc.freeze()`` (and a generous gen-0 threshold), SCHED_FIFO, CPU affinity, ``mlockall`` and
``/dev/cpu_dma_latency`` = 0. Nothing here reads the clock for the control logic: the loop
hands out tick numbers, time in the logic is ``tick * period``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import sys
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["RtLoop", "LoopStats", "harden", "percentiles_us"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2


def _warn(prog: str, text: str) -> None:
    print(f"{prog}: warning: {text}; continuing without it", file=sys.stderr, flush=True)


def harden(prog: str, *, fifo_priority: int | None = 80, cpu: int | None = None,
           lock_memory: bool = True, dma_latency: bool = True) -> dict:
    """Apply real-time settings where permitted; return what was applied (for the summary).

    The returned dict holds the open /dev/cpu_dma_latency file under "_dma_fd" (keep it
    referenced: closing it drops the latency request)."""
    applied: dict = {}
    gc.collect()
    gc.freeze()  # objects created so far are never scanned again
    gc.set_threshold(100_000, 50, 50)
    applied["gc_freeze"] = True
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            applied["sched_fifo"] = fifo_priority
        except (OSError, AttributeError) as exc:
            _warn(prog, f"SCHED_FIFO priority {fifo_priority} not permitted ({exc})")
            applied["sched_fifo"] = None
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            applied["cpu_affinity"] = cpu
        except (OSError, AttributeError, ValueError) as exc:
            _warn(prog, f"CPU affinity to CPU {cpu} not permitted ({exc})")
            applied["cpu_affinity"] = None
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            applied["mlockall"] = True
        except (OSError, AttributeError) as exc:
            _warn(prog, f"mlockall not permitted ({exc})")
            applied["mlockall"] = False
    if dma_latency:
        try:
            fd = open("/dev/cpu_dma_latency", "wb", buffering=0)
            fd.write(struct.pack("i", 0))
            applied["_dma_fd"] = fd
            applied["cpu_dma_latency_us"] = 0
        except OSError as exc:
            _warn(prog, f"/dev/cpu_dma_latency not available ({exc.strerror or exc})")
            applied["cpu_dma_latency_us"] = None
    return applied


def percentiles_us(samples_ns, qs=(50, 99, 99.9)) -> dict:
    """p50/p99/p99.9/max in µs of nanosecond samples (None if empty)."""
    a = np.asarray(samples_ns, dtype=float)
    keys = [f"p{q:g}".replace(".", "_") for q in qs]
    if a.size == 0:
        return {**{k: None for k in keys}, "max": None}
    vals = np.percentile(a, qs) / 1000.0
    out = {k: round(float(v), 1) for k, v in zip(keys, vals)}
    out["max"] = round(float(a.max()) / 1000.0, 1)
    return out


@dataclass
class LoopStats:
    """Per-tick samples (ns) kept in lists, summarized at exit."""
    ticks: int = 0
    overruns: int = 0  # ticks whose work ended after the next deadline
    skipped: int = 0  # deadlines skipped after an overrun (not caught up)
    lateness_ns: list = field(default_factory=list)
    compute_ns: list = field(default_factory=list)
    sensor_age_ns: list = field(default_factory=list)

    def summary(self, period_s: float | None) -> dict:
        return {
            "period_us": None if period_s is None else round(period_s * 1e6, 1),
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped_deadlines": self.skipped,
            "wake_lateness_us": percentiles_us(self.lateness_ns),
            "compute_us": percentiles_us(self.compute_ns, (50, 99)),
            "sensor_age_us": percentiles_us(self.sensor_age_ns, (50, 99)),
        }


def format_stats(prog: str, s: dict) -> str:
    def f(d, keys):
        return " ".join(f"{k}={'-' if d.get(k) is None else d[k]}" for k in keys)
    lines = [f"{prog}: loop statistics: ticks={s['ticks']} overruns={s['overruns']} skipped={s.get('skipped_deadlines')} period_us={s['period_us']}",
             f"{prog}:   wake lateness us   {f(s['wake_lateness_us'], ('p50', 'p99', 'p99_9', 'max'))}",
             f"{prog}:   compute per tick us {f(s['compute_us'], ('p50', 'p99', 'max'))}",
             f"{prog}:   sensor age at use us {f(s['sensor_age_us'], ('p50', 'p99', 'max'))}"]
    return "\n".join(lines)


class RtLoop:
    """Absolute-deadline periodic loop: ``start()``, then ``wait()`` before each tick's work
    and ``done()`` after it."""

    def __init__(self, period_s: float = 0.001, spin_s: float = 150e-6,
                 stats: LoopStats | None = None) -> None:
        if not period_s > 0:
            raise ValueError(f"loop period: expected > 0 s, got {period_s!r}")
        self.period_ns = int(round(period_s * 1e9))
        self.spin_ns = int(round(spin_s * 1e9))
        self.stats = stats or LoopStats()
        self.t0_ns = 0
        self.k = 0  # index of the deadline being waited for / worked on
        self._tick_start = 0

    def start(self, t0_ns: int | None = None) -> None:
        self.t0_ns = time.monotonic_ns() if t0_ns is None else t0_ns
        self.k = -1

    def deadline_ns(self, k: int) -> int:
        return self.t0_ns + k * self.period_ns

    def wait(self) -> int:
        """Block until the next deadline; return the tick index (skips missed deadlines)."""
        mono = time.monotonic_ns
        k = self.k + 1
        now = mono()
        late_k = (now - self.t0_ns) // self.period_ns  # last deadline already passed
        if late_k > k:  # the previous tick ran past one or more deadlines: skip them
            self.stats.skipped += int(late_k - k)
            k = int(late_k)
        deadline = self.deadline_ns(k)
        remaining = deadline - now - self.spin_ns
        if remaining > 0:
            time.sleep(remaining / 1e9)
        while (now := mono()) < deadline:
            pass
        self.k = k
        self.stats.ticks += 1
        self.stats.lateness_ns.append(now - deadline)
        self._tick_start = now
        return k

    def done(self) -> int:
        """End of the tick's work: record compute time (ns); count an overrun if past the next deadline."""
        end = time.monotonic_ns()
        self.stats.compute_ns.append(end - self._tick_start)
        if end > self.deadline_ns(self.k + 1):
            self.stats.overruns += 1
        return end - self._tick_start

    def now_s(self) -> float:
        """Seconds since start() on the monotonic clock (for E2E timeouts)."""
        return (time.monotonic_ns() - self.t0_ns) / 1e9


def drain(bus, handle) -> int:
    """Hand every frame already queued on `bus` to handle(frame); never block.

    ``bus.recv(0)`` alone stops at the first frame the bus's software filters drop (on
    udp_multicast a node's own frames come back and are filtered), leaving the rest queued;
    with a pollable file descriptor the socket itself is asked whether more is waiting."""
    import select
    n = 0
    fd = -1
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        fd = -1
    if fd is None or fd < 0:
        while (frame := bus.recv(0)) is not None:
            handle(frame)
            n += 1
        return n
    poll = select.poll()
    poll.register(fd, select.POLLIN)
    while poll.poll(0):
        frame = bus.recv(0)
        if frame is not None:
            handle(frame)
            n += 1
    return n


def enlarge_receive_buffer(bus, nbytes: int = 4 << 20) -> int | None:
    """Ask for a larger socket receive buffer (SO_RCVBUFFORCE as root, else SO_RCVBUF up to
    rmem_max) so a reader stalled for tens of ms (VM pauses) loses no frames. Returns the size
    granted, or None if the bus has no socket we know."""
    import socket
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None) or getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, nbytes)
            break
        except OSError:
            continue
    try:
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    except OSError:
        return None
