"""Functional realtime tests on a shared machine: how they retry, and how every try is
reported.

The host pauses a vCPU for 1-3 ms in most 20 s runs, and in a bad hour it kept a 1 ms loop
that sleeps between its ticks off its CPU for a quarter of the time and more, in pauses of up
to 20 ms (BENCHMARKS.md): a 1 ms loop cannot keep time then, and a realtime run may miss for
reasons that are not the product's. Each node measures,
in the same run, the time it was kept off its CPU (dbc/node/loop.py: wall time that was
neither its CPU time nor a sleep it asked for), so a try that missed is judged on two counts:

- a miss in a run the host did not disturb (``host_disturbance`` finds nothing) is the
  product's: MAX_MISSES of those are tolerated, one more fails the test;
- a miss in a run the host disturbed is tried again, up to HOST_TRIES tries in all; if every
  try is disturbed, the test fails all the same (never a skip), saying so. Before such a
  retry the test waits, up to CALM_WAIT_S, for the host to be calm (tests/host_probe.py: a
  1 ms loop on every CPU for 2 s kept off its CPU less than CALM_OFF_SHARE of the time, no
  tick longer than DISTURBED_PAUSE_US); what it saw is recorded with the try.

Overruns the time off the CPU explains (``overruns_off_cpu``: had the loop run, the tick
would have ended before the deadline; and the few right after, on the work the pause left
behind, dbc/node/loop.py) are not the loop's own and do not count against OVERRUN_BUDGET. Every try is recorded on the test (``user_properties``: what missed and
what the host did, try by try) and the session ends with a table of them
(tests/conftest.py), so a green suite still says how many runs missed on the way.
"""
from __future__ import annotations

import time

import pytest

MAX_MISSES = 1  # misses in undisturbed runs that a test tolerates
HOST_TRIES = 5  # tries in all while the misses fall in runs the host disturbed
# The loop's own overruns a node may have in one run (ticks whose work ran past the next
# deadline, less those the time off the CPU explains).
OVERRUN_BUDGET = 6
# A run the host disturbed: a node lost more than this off its CPU in one tick (with the
# period and the phase, enough for a 3.5-period gap on the bus: a timeout) ...
DISTURBED_PAUSE_US = 2000.0
# ... or more than this share of the run's time in all.
DISTURBED_SHARE = 0.01
PROPERTY = "realtime_tries"
CALM_WAIT_S = 30.0  # at most this long before a retry, for a calm host
CALM_OFF_SHARE = 0.005


class Disturbance(str):
    """What the host did to a run (not a miss in itself): a miss beside it is the host's."""


def host_disturbance(summary: dict) -> list[Disturbance]:
    """Each node that the host kept off its CPU long enough to make the run miss."""
    lp = (summary or {}).get("loop") or {}
    out = []
    for node, stats in (("TCU", lp), ("plant", lp.get("plant") or {})):
        off, ticks = stats.get("off_cpu") or {}, stats.get("ticks") or 0
        period_ms = (stats.get("period_us") or 1000.0) / 1000.0
        longest, total = off.get("max_us") or 0.0, off.get("total_ms") or 0.0
        if longest > DISTURBED_PAUSE_US or (ticks and total > DISTURBED_SHARE * ticks * period_ms):
            out.append(Disturbance(f"host: {node} kept off its CPU {total:g} ms in {ticks} ticks, "
                                   f"longest {longest / 1000:.1f} ms"))
    return out


def loop_misses(summary: dict) -> list[str]:
    """The loop's own overruns over the budget, per node (empty: within it), and what the
    host did to the run (``Disturbance`` entries, which are not misses in themselves)."""
    lp = summary.get("loop") or {}
    why: list[str] = []
    for node, stats in (("TCU", lp), ("plant", lp.get("plant") or {})):
        n, off = stats.get("overruns"), stats.get("overruns_off_cpu")
        own = None if n is None or off is None else n - off
        if own is None or own > OVERRUN_BUDGET:
            why.append(f"{node} overruns {n} ({off} explained off CPU) > {OVERRUN_BUDGET}")
    return why + host_disturbance(summary)


def wait_for_calm_host(max_s: float = CALM_WAIT_S) -> dict:
    """Probe the host (2 s at a time) until it is calm or ``max_s`` has passed; the last
    probe's figures, with ``calm`` and ``waited_s``."""
    from tests.host_probe import host_state
    t0 = time.monotonic()
    while True:
        st = host_state(2.0)
        st["calm"] = (st["off_ms"] < CALM_OFF_SHARE * st["seconds"] * 1000
                      and st["longest_us"] < DISTURBED_PAUSE_US)
        st["waited_s"] = round(time.monotonic() - t0, 1)
        if st["calm"] or st["waited_s"] >= max_s:
            return st


def retry(request, attempt, calm=wait_for_calm_host):
    """Run ``attempt(i)`` (i = 1, 2, ...), which returns ``(result, why)``: the reasons the
    try missed (empty: it met the test's bar), with any ``Disturbance`` beside them. Returns
    the first result without misses; fails the test once more than MAX_MISSES undisturbed
    tries missed, or after HOST_TRIES tries. ``calm()`` is called before a try that follows
    a disturbed one."""
    tries = []
    try:
        own, before = 0, None
        for i in range(1, HOST_TRIES + 1):
            result, why = attempt(i)
            host = [w for w in why if isinstance(w, Disturbance)]
            missed = [w for w in why if not isinstance(w, Disturbance)]
            tries.append({"try": i, "missed": missed, "host": [str(h) for h in host], "host_before": before})
            if not missed:
                return result
            own += not host
            if own > MAX_MISSES:
                break
            before = calm() if host and i < HOST_TRIES else None
        undisturbed = sum(not t["host"] for t in tries)
        pytest.fail(f"{len(tries)} tries missed ({undisturbed} in runs the host did not disturb; "
                    f"at most {MAX_MISSES} of those, {HOST_TRIES} tries in all):\n" +
                    "\n".join(f"  try {t['try']}: {'; '.join(t['missed'])}"
                              + (f" [{'; '.join(t['host'])}]" if t["host"] else "") for t in tries),
                    pytrace=False)
    finally:
        request.node.user_properties.append((PROPERTY, tries))
