"""A probe of the host, for the realtime tests' retries: a 1 ms loop like the nodes' (sleep
slices, SCHED_FIFO where permitted, pinned to one CPU) on every CPU at once, measuring the
time it was kept off its CPU (wall time that is neither its CPU time nor a sleep it asked
for), as dbc/node/loop.py does. Run as ``python -m tests.host_probe SECONDS CPU``: prints
``off_ms max_us``."""
from __future__ import annotations

import os
import subprocess
import sys
import time


def probe(seconds: float, cpu: int) -> tuple[float, float]:
    """(ms off the CPU in all, longest in one tick µs) of a 1 ms loop on ``cpu``."""
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    except (OSError, AttributeError):
        pass
    mono, cpu_ns = time.monotonic_ns, time.process_time_ns
    start = mono()
    end = start + int(seconds * 1e9)
    k, off_all, off_max = 0, 0, 0
    while (now := mono()) < end:
        k += 1
        deadline = start + k * 1_000_000
        c0, w0, slept = cpu_ns(), now, 0
        while (left := deadline - mono()) > 50_000:
            ask = min(left - 50_000, 100_000)
            t = mono()
            time.sleep(ask / 1e9)
            slept += min(mono() - t, ask)
        while mono() < deadline:
            pass
        w1 = mono()
        off = max(0, (w1 - w0) - (cpu_ns() - c0) - slept)
        off_all += off
        off_max = max(off_max, off)
        if w1 - deadline > 1_000_000:  # a pause past a whole period: skip, as the nodes do
            k = (w1 - start) // 1_000_000
    return off_all / 1e6, off_max / 1e3


def host_state(seconds: float = 2.0) -> dict:
    """The probe on every allowed CPU at once: the worst CPU's figures."""
    cpus = sorted(os.sched_getaffinity(0))
    procs = [subprocess.Popen([sys.executable, "-m", "tests.host_probe", str(seconds), str(c)],
                              stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
             for c in cpus]
    off, longest = 0.0, 0.0
    for p in procs:
        out, _ = p.communicate(timeout=seconds + 30)
        a, b = (float(x) for x in out.split())
        off, longest = max(off, a), max(longest, b)
    return {"seconds": seconds, "off_ms": round(off, 2), "longest_us": round(longest, 1)}


if __name__ == "__main__":
    a, b = probe(float(sys.argv[1]), int(sys.argv[2]))
    print(f"{a:.3f} {b:.1f}")
