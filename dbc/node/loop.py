"""Fixed-period loop on absolute deadlines, and its statistics.

``RtLoop.wait()`` sleeps until ~``spin_s`` before the next deadline, then spins on the
monotonic clock up to it, so the wake-up is accurate to a few µs when the OS lets us run.
It sleeps in slices of at most ``idle_slice_s``: in a virtual machine a vCPU that idles
longer than the host's halt-polling window (KVM: 200 µs by default) gives its physical CPU
away, and the next tick then runs on cold caches, at about half speed (docs/timing.md).
Between slices it runs the node's ``idle`` work while the deadline is more than ``spin_s`` +
``idle_margin_s`` away: one small item per call (one received frame: frames are taken as they
arrive, as a CAN receive interrupt would, and the tick reads the latest; or one deferred
review frame to send), so that the deadline is looked at again after each. ``idle()`` returns
whether it did something; it is called again at once if so, else the loop sleeps. Given the
bus's file descriptor (``wake_fd``) a slice ends early when a frame arrives.
Deadlines are absolute (``t0 + k * period``): lateness never accumulates. A tick whose work
ends after the next deadline is an overrun; missed deadlines are skipped (counted), never
caught up in a burst. Nothing here reads the clock for the logic: the loop hands out tick
numbers, time in the logic is ``tick * period``.

Per-tick samples go into arrays allocated before the loop starts (``LoopStats(capacity)``):
no allocation in a tick.

Time off the CPU. Each tick also reads the process's CPU clock (which the kernel stops while
the vCPU is paused by the host or the process is pre-empted: it counts the host's steal
apart). Wall time that is neither CPU time nor a sleep the loop asked for is time the loop
was kept off its CPU. An overrun that this time explains (had the loop run, it would have
ended before the deadline) is counted apart (``overruns_off_cpu``), and every tick that lost
more than ``OFF_CPU_SPAN_NS`` is kept as a span of wall-clock time, so that a gap on the bus
can be laid beside the pauses that caused it. The whole process's CPU time is used, not the
thread's, so a wait for the GIL while our own helper thread runs stays ours. A sleep is
credited for at most what it asked: a timer that wakes the loop late counts as time off the
CPU, but only the part of the wait's loss that made the tick late can explain an overrun.
A pause also leaves work behind: the frames that queued while the loop was off its CPU, and
the review frames its late tick had no idle time for, fall into the next ticks, which may
overrun on their own CPU time (seen after the host's 2-3 ms pauses: 2-4 ticks in a row at
1.1-1.3 ms). So the overruns that directly follow an explained one are the pause's too, for
at most as many ticks as the pause was long in periods, plus one; a tick on time ends that.
"""
from __future__ import annotations

import select
import time

import numpy as np

__all__ = ["RtLoop", "LoopStats", "RunningClock", "percentiles_us", "format_stats", "OFF_CPU_SPAN_NS"]

OFF_CPU_SPAN_NS = 200_000  # a tick that lost more than this off its CPU is kept as a span
MAX_SPANS = 500  # spans kept per run (the rest are counted)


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


class _Samples:
    """A preallocated int64 series; samples past the capacity are counted, not stored."""
    __slots__ = ("a", "n", "lost")

    def __init__(self, capacity: int) -> None:
        self.a = np.zeros(max(int(capacity), 1), dtype=np.int64)
        self.n = 0
        self.lost = 0

    def add(self, v: int) -> None:
        if self.n < self.a.shape[0]:
            self.a[self.n] = v
            self.n += 1
        else:
            self.lost += 1

    def values(self) -> np.ndarray:
        return self.a[:self.n]


class LoopStats:
    """Tick counts and per-tick samples (ns), summarized at exit."""

    def __init__(self, capacity: int = 100_000) -> None:
        self.ticks = 0
        self.overruns = 0  # ticks whose work ended after the next deadline
        self.overruns_off_cpu = 0  # ... of which the time kept off the CPU explains
        self.skipped = 0  # deadlines missed (overrun, or a pause) and skipped, not caught up
        self.off_cpu_ns = 0  # time the loop was kept off its CPU, in all
        self.off_cpu_max_ns = 0
        self.off_cpu_ticks = 0  # ticks that lost more than OFF_CPU_SPAN_NS
        self.spans: list[tuple[float, float, float]] = []  # (wall start s, wall end s, off µs)
        self.lateness = _Samples(capacity)
        self.compute = _Samples(capacity)
        self.sensor_age = _Samples(capacity)

    def summary(self, period_s: float | None) -> dict:
        return {
            "period_us": None if period_s is None else round(period_s * 1e6, 1),
            "ticks": self.ticks,
            "overruns": self.overruns,
            "overruns_off_cpu": self.overruns_off_cpu,
            "skipped_deadlines": self.skipped,
            "off_cpu": {"total_ms": round(self.off_cpu_ns / 1e6, 3),
                        "max_us": round(self.off_cpu_max_ns / 1e3, 1),
                        "ticks_over_span": self.off_cpu_ticks,
                        "span_us": OFF_CPU_SPAN_NS / 1e3,
                        "spans": [[round(a, 6), round(b, 6), round(u, 1)] for a, b, u in self.spans]},
            "wake_lateness_us": percentiles_us(self.lateness.values()),
            "compute_us": percentiles_us(self.compute.values(), (50, 99)),
            "sensor_age_us": percentiles_us(self.sensor_age.values(), (50, 99)),
        }


def format_stats(prog: str, s: dict) -> str:
    def f(d, keys):
        d = d or {}
        return " ".join(f"{k}={'-' if d.get(k) is None else d[k]}" for k in keys)
    off = s.get("off_cpu") or {}
    lines = [f"{prog}: loop statistics: ticks={s['ticks']} overruns={s['overruns']} "
             f"(off CPU {s.get('overruns_off_cpu')}) skipped={s.get('skipped_deadlines')} "
             f"period_us={s['period_us']}",
             f"{prog}:   off CPU total_ms={off.get('total_ms')} max_us={off.get('max_us')} "
             f"ticks>{off.get('span_us')}us={off.get('ticks_over_span')}",
             f"{prog}:   wake lateness us   {f(s['wake_lateness_us'], ('p50', 'p99', 'p99_9', 'max'))}",
             f"{prog}:   compute per tick us {f(s['compute_us'], ('p50', 'p99', 'max'))}",
             f"{prog}:   sensor age at use us {f(s['sensor_age_us'], ('p50', 'p99', 'max'))}"]
    for part, d in (s.get("breakdown_us") or {}).items():
        lines.append(f"{prog}:   {part + ' us':<20} {f(d, ('p50', 'p99', 'max'))}")
    return "\n".join(lines)


class RtLoop:
    """Absolute-deadline periodic loop: ``start()``, then ``wait()`` before each tick's work
    and ``done()`` after it."""

    def __init__(self, period_s: float = 0.001, spin_s: float = 50e-6,
                 stats: LoopStats | None = None, idle_slice_s: float = 100e-6,
                 idle_margin_s: float = 30e-6) -> None:
        if not period_s > 0:
            raise ValueError(f"loop period: expected > 0 s, got {period_s!r}")
        self.period_ns = int(round(period_s * 1e9))
        self.spin_ns = int(round(spin_s * 1e9))
        self.slice_ns = max(int(round(idle_slice_s * 1e9)), 1)
        self.idle_margin_ns = int(round(idle_margin_s * 1e9))
        self.idle_ns = 0  # idle work done in the last wait()
        self.late_ns = 0  # how late the last wait() woke
        self.stats = stats or LoopStats()
        self.t0_ns = 0
        self.k = 0  # index of the deadline being waited for / worked on
        self.tick_start_ns = 0
        self.voluntary_ns = 0  # waits the tick's work chose (see waited()), reset at each wake
        self._wait_in_ns = 0  # when wait() was entered (the previous tick's end)
        self._cpu_wake_ns = 0  # the process's CPU clock at the wake
        self._off_late_ns = 0  # the part of this tick's lateness spent off the CPU
        self._off_wait_ns = 0  # time off the CPU in the wait before this tick
        self._carry_ns = 0  # an overrun explained off CPU makes the next tick late: that part
        self._backlog_ticks = 0  # overruns in a row still explained by the last pause (module doc)

    def start(self, t0_ns: int | None = None) -> None:
        self.t0_ns = time.monotonic_ns() if t0_ns is None else t0_ns
        self.k = -1

    def deadline_ns(self, k: int) -> int:
        return self.t0_ns + k * self.period_ns

    def wait(self, idle=None, wake_fd: int | None = None) -> int:
        """Block until the next deadline; return the tick index (skips missed deadlines).
        ``idle()``: work to do between sleep slices (see the module doc)."""
        mono, cpu = time.monotonic_ns, time.process_time_ns
        sleep = time.sleep if wake_fd is None else (lambda s: select.select((wake_fd,), (), (), s))
        k = self.k + 1
        now = w_in = mono()
        c_in = cpu()
        slept = 0  # sleep we asked for (what of it we got, at most what we asked)
        k, deadline = self._skip_missed(k, now)
        remaining = deadline - now - self.spin_ns
        self.idle_ns = 0
        while remaining > 0:
            if idle is not None and remaining > self.idle_margin_ns:
                t = mono()
                worked = idle()
                now = mono()
                self.idle_ns += now - t
                remaining = deadline - now - self.spin_ns
                if worked:
                    continue  # more may be waiting: look again before sleeping
                if remaining <= 0:
                    break
            ask = min(remaining, self.slice_ns)
            t_s = mono()
            sleep(ask / 1e9)
            now = mono()
            slept += min(now - t_s, ask)
            # slept through a whole period (the process or the machine paused): skip to the
            # deadline now due before anything is judged on the running clock
            k, deadline = self._skip_missed(k, now)
            remaining = deadline - now - self.spin_ns
        while (now := mono()) < deadline:
            pass
        k, deadline = self._skip_missed(k, now)  # a pause in the spin itself
        self.k = k
        self.stats.ticks += 1
        self.late_ns = now - deadline
        self.stats.lateness.add(self.late_ns)
        self.tick_start_ns = now
        self._cpu_wake_ns = cpu()
        self._wait_in_ns = w_in
        self._off_wait_ns = max(0, (now - w_in) - (self._cpu_wake_ns - c_in) - slept)
        self._off_late_ns = min(self.late_ns, self._off_wait_ns + self._carry_ns)
        self.voluntary_ns = 0
        return k

    def waited(self, ns: int) -> None:
        """The tick's work chose to wait ``ns`` (a bounded wait for a late frame): that wall
        time is the loop's own, not time kept off the CPU."""
        self.voluntary_ns += ns

    def _skip_missed(self, k: int, now: int) -> tuple[int, int]:
        """Tick k, or the last deadline already passed if deadline k was missed by more than
        a period (the missed ones counted as skipped); and its deadline."""
        late_k = (now - self.t0_ns) // self.period_ns
        if late_k > k:
            self.stats.skipped += int(late_k - k)
            k = int(late_k)
        return k, self.t0_ns + k * self.period_ns

    def done(self) -> int:
        """End of the tick's work: record compute time (ns); count an overrun if past the next deadline."""
        end = time.monotonic_ns()
        work_cpu = time.process_time_ns() - self._cpu_wake_ns
        st = self.stats
        st.compute.add(end - self.tick_start_ns)
        off_work = max(0, (end - self.tick_start_ns) - work_cpu - self.voluntary_ns)
        over = end - (self.t0_ns + (self.k + 1) * self.period_ns)
        self._carry_ns = 0
        off = self._off_wait_ns + off_work
        if over > 0:
            st.overruns += 1
            if off_work + self._off_late_ns >= over:  # had the loop run, it would have made it
                st.overruns_off_cpu += 1
                self._carry_ns = over
                self._backlog_ticks = max(self._backlog_ticks - 1, -(-off // self.period_ns) + 1)
            elif self._backlog_ticks > 0:  # the work the pause left behind
                st.overruns_off_cpu += 1
                self._backlog_ticks -= 1
        else:
            self._backlog_ticks = 0
        st.off_cpu_ns += off
        if off > st.off_cpu_max_ns:
            st.off_cpu_max_ns = off
        if off > OFF_CPU_SPAN_NS:
            st.off_cpu_ticks += 1
            if len(st.spans) < MAX_SPANS:  # rare: the wall clock is read only here
                wall = time.time()
                st.spans.append((wall - (end - self._wait_in_ns) / 1e9, wall, off / 1e3))
        return end - self.tick_start_ns


class RunningClock:
    """The node's own running time, on which it judges its peer's frames: the monotonic clock
    less the deadlines its loop skipped (the time this process did not run). When the whole
    machine pauses (a VM host pause of 1-26 ms) the peer stopped too, and the frames it could
    not send are not its fault; when only this process stalled, the peer's frames waited in
    the queue. Either way the gap is not the peer's. A peer that really stops is still
    detected after the timeout of our own running time; the stall itself stays visible in
    the loop statistics (skipped deadlines)."""

    def __init__(self, loop: RtLoop) -> None:
        self.loop = loop

    def now(self, monotonic_s: float) -> float:
        lp = self.loop
        # deadlines passed beyond the one being waited for or worked towards: a pause the
        # loop has not counted yet (it skips them at its next look at the clock)
        behind = (int(monotonic_s * 1e9) - lp.t0_ns) // lp.period_ns - (lp.k + 1)
        missed = lp.stats.skipped + (behind if behind > 0 else 0)
        return monotonic_s - missed * lp.period_ns / 1e9
