"""Real-time settings for a node process, each applied where the platform permits and
warned about once otherwise: ``gc.freeze()`` (and a generous gen-0 threshold), SCHED_FIFO
with a 100 µs GIL switch interval, CPU affinity (the process's other threads too),
``mlockall`` and ``/dev/cpu_dma_latency`` = 0; and a larger socket receive
buffer, so that a reader stalled for tens of ms (VM pauses) loses no frames."""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import socket
import struct
import sys
import threading

__all__ = ["harden", "enlarge_receive_buffer", "cpus", "GcWatch"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2
GIL_SWITCH_INTERVAL_S = 100e-6  # a waiting thread asks for the GIL after this long
# Python's socket module has no SO_RCVBUFFORCE (Linux: 33, <asm-generic/socket.h>). Without
# it the request fell back to SO_RCVBUF, capped at net.core.rmem_max: 212992 on a stock kernel
# (a 425984-byte buffer, some 470 CAN frames: every node in the vcan0 guest had that), which
# a reader behind by a few hundred frames overflows (an XCP master taking 3 DTOs a step).
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)


def _warn(prog: str, text: str) -> None:
    print(f"{prog}: warning: {text}; continuing without it", file=sys.stderr, flush=True)


def cpus() -> list[int]:
    """The CPUs this process may run on."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def allowed_cpu(position: int) -> int | None:
    """The allowed CPU at `position` of the sorted list (0: the first, -1: the last), where
    the nodes pin themselves by default: the TCU on the last, the plant on the first."""
    c = cpus()
    return c[position] if c else None


def _pin_other_threads(cpu: int) -> None:
    """The process's other threads (started before, at normal priority) onto the loop's CPU:
    there they run only while the loop sleeps or waits for the GIL, and one that holds the
    GIL is never preempted by the other CPU's node, which would make the loop wait for it
    as long as that node runs (priority inversion through the GIL)."""
    me = threading.get_native_id()
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return
    for tid in tids:
        if tid != me:
            try:
                os.sched_setaffinity(tid, {cpu})
            except OSError:
                pass  # a thread that ended meanwhile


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
        # A helper thread (the TCU's DTC-memory writer) that holds the GIL when the loop wakes
        # makes the loop wait for it up to the switch interval: 5 ms by default.
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        applied["gil_switch_interval_us"] = GIL_SWITCH_INTERVAL_S * 1e6
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            applied["cpu_affinity"] = cpu
        except (OSError, AttributeError, ValueError) as exc:
            _warn(prog, f"CPU affinity to CPU {cpu} not permitted ({exc})")
            applied["cpu_affinity"] = None
        else:
            _pin_other_threads(cpu)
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


def enlarge_receive_buffer(bus, nbytes: int = 4 << 20) -> int | None:
    """Ask for a larger socket receive buffer (SO_RCVBUFFORCE as root, else SO_RCVBUF up to
    rmem_max). Returns the size granted, or None if the bus has no socket we know."""
    inner = getattr(bus, "wrapped", bus)  # a wrapping bus (dbc.node.shell) hands its own bus
    sock = getattr(getattr(inner, "_multicast", None), "_socket", None) or getattr(inner, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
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


class GcWatch:
    """Counts the garbage collector's passes and their longest pause from now on (a pass in
    a tick is a pause of the loop): for the node's statistics."""

    def __init__(self) -> None:
        import time
        self._clock = time.perf_counter_ns
        self.passes = [0, 0, 0]
        self.longest_us = 0.0
        self._t0 = 0
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = self._clock()
        else:
            self.passes[info["generation"]] += 1
            self.longest_us = max(self.longest_us, (self._clock() - self._t0) / 1e3)

    def report(self) -> dict:
        return {"passes_by_generation": list(self.passes), "longest_pause_us": round(self.longest_us, 1)}
