"""Reading the bus without blocking a node's loop: poll briefly for a frame that is due any
moment (lockstep), take everything already queued, or one item of idle work at a time
(realtime). These are the only parts of the node layer that touch the bus itself; frame_io
decides what a received frame means."""
from __future__ import annotations

import os
import select
import time

import can

__all__ = ["LOCKSTEP_SPIN_S", "Drain", "IdleWork", "recv_soon"]

# Lockstep: how long a node polls for its peer's answer before it blocks. Polling saves the
# wake-up of a blocked process, but only while every node has a CPU of its own: three nodes
# (plant, TCU, recorder) on two CPUs, or two runs side by side, and the poller holds the CPU
# its peer needs. On this 2-CPU machine, loaded, a nominal run stepped at 0.075 simulated s
# per wall s polling 2 ms, 0.19-0.47 polling 0.2 ms (yielding), 0.39-0.69 blocking at once
# (BENCHMARKS.md).
LOCKSTEP_SPIN_S = 0.0


def recv_soon(bus: can.BusABC, spin_s: float, timeout_s: float) -> can.Message | None:
    """The next frame, when one is due any moment (lockstep: the peer answers within a step):
    poll for up to spin_s, then wait up to timeout_s. Polling skips the wake-up of a blocked
    process (tens of µs in a VM) on each of the peer's frames."""
    t_end = time.perf_counter() + spin_s
    while True:
        frame = bus.recv(0)
        if frame is not None:
            return frame
        if time.perf_counter() > t_end:
            return bus.recv(timeout_s)
        os.sched_yield()  # a peer waiting for this CPU runs first (a busy machine, a shared core)


class Drain:
    """Hand every frame already queued on `bus` to handle(frame); never block. ``Drain(bus)``
    once, then ``drain(handle)`` as often as wanted: an empty queue costs one poll() call.

    ``bus.recv(0)`` returns None when the queue is empty, but also when the bus's software
    filters dropped the frame it read: after a None the socket itself is asked whether more
    is waiting."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        try:
            fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError, ValueError):
            fd = -1
        self.fd = fd if fd is not None and fd >= 0 else None  # to wait on, where there is one
        self._poll = None
        if fd is not None and fd >= 0:
            self._poll = select.poll()
            self._poll.register(fd, select.POLLIN)

    def one(self, handle) -> int:
        """Hand at most one queued frame to handle(frame): idle work between sleep slices,
        where the loop looks at its deadline again after each frame (a burst of frames must
        not run the node past its tick)."""
        if self._poll is not None and not self._poll.poll(0):
            return 0
        frame = self.bus.recv(0)
        if frame is None:
            return 0
        handle(frame)
        return 1

    def __call__(self, handle) -> int:
        poll, recv = self._poll, self.bus.recv
        if poll is not None and not poll.poll(0):
            return 0
        n = 0
        while True:
            frame = recv(0)
            if frame is not None:
                handle(frame)
                n += 1
                continue
            if poll is None or not poll.poll(0):
                return n


class IdleWork:
    """A realtime node's work between its loop's sleep slices (``RtLoop.wait(idle)``), one item
    per call: a frame the tick left to send (``defer``: the step's review frames, which a
    control loop sends after its command, as an ECU's lower-priority task would), else one
    received frame for ``handle``, else one item of ``extra()`` (work of the lowest priority,
    e.g. diagnostics; it returns whether it did something). ``flush()`` at the start of a tick
    sends what the idle time had no room for."""

    def __init__(self, bus: can.BusABC, drain_: Drain, handle, extra=None) -> None:
        self.bus, self.drain, self.handle, self.extra = bus, drain_, handle, extra
        self.pending = iter(())

    def defer(self, frames) -> None:
        self.pending = iter(frames)

    def flush(self) -> None:
        for f in self.pending:
            self.bus.send(f)

    def __call__(self) -> int:
        f = next(self.pending, None)
        if f is not None:
            self.bus.send(f)
            return 1
        if self.drain.one(self.handle):
            return 1
        return self.extra() if self.extra is not None else 0
