"""dbc.node loop statistics and the node shell, and the runners' bad-input handling (no timing asserted)."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dbc.node.loop import LoopStats, RtLoop, format_stats, percentiles_us

ROOT = Path(__file__).resolve().parents[1]


def test_percentiles_and_empty():
    p = percentiles_us([1000, 2000, 3000, 1_000_000])
    assert p["max"] == 1000.0 and p["p50"] == 2.5
    assert percentiles_us([])["max"] is None


def test_loop_counts_ticks_and_never_catches_up():
    loop = RtLoop(0.001, spin_s=0.0)
    loop.start(t0_ns=0)  # deadlines long past: the first wait skips to the latest one
    k = loop.wait()
    assert k > 1000 and loop.stats.skipped == k and loop.stats.ticks == 1
    loop.done()
    s = loop.stats.summary(0.001)
    assert s["ticks"] == 1 and s["wake_lateness_us"]["p50"] is not None
    assert "ticks=1" in format_stats("tcu", s)


class _FakeTime:
    """Simulated time for RtLoop: sleep() advances it, every clock read costs 1 µs of CPU;
    work() runs on the CPU, pause() is the host holding the vCPU (wall time, no CPU)."""

    def __init__(self) -> None:
        self.ns = 0
        self.cpu_ns = 0

    def monotonic_ns(self) -> int:
        self.ns += 1_000
        self.cpu_ns += 1_000
        return self.ns

    def process_time_ns(self) -> int:
        return self.cpu_ns

    def time(self) -> float:
        return 1e9 + self.ns / 1e9

    def sleep(self, s: float) -> None:
        self.ns += int(s * 1e9)

    def work(self, us: float) -> None:
        self.ns += int(us * 1000)
        self.cpu_ns += int(us * 1000)

    def pause(self, us: float) -> None:
        self.ns += int(us * 1000)


def test_overruns_split_by_time_off_the_cpu(monkeypatch):
    """An overrun that a pause off the CPU explains is counted apart from one the loop's own
    work caused; the tick a pause made late inherits it; each pause is kept as a wall span."""
    import dbc.node.loop as loopmod
    fake = _FakeTime()
    monkeypatch.setattr(loopmod, "time", fake)
    loop = RtLoop(0.001, spin_s=50e-6)
    loop.start(t0_ns=1_000_000)
    st = loop.stats

    def tick(work_us=100, pause_us=0, chosen_wait_us=0):
        loop.wait()
        fake.work(work_us)
        fake.pause(pause_us)
        if chosen_wait_us:  # a wait the work chose (the TCU's wait for a late sample)
            fake.sleep(chosen_wait_us / 1e6)
            loop.waited(int(chosen_wait_us * 1000))
        loop.done()

    tick()
    assert st.overruns == 0 and st.off_cpu_ticks == 0 and st.off_cpu_max_ns < 20_000
    tick(work_us=100, pause_us=1500)  # the host holds us 1.5 ms mid-tick: its overrun
    assert (st.overruns, st.overruns_off_cpu) == (1, 1)
    assert len(st.spans) == 1 and st.spans[0][2] >= 1500 and st.spans[0][1] - st.spans[0][0] >= 1.5e-3
    tick(work_us=900)  # woke late by that overrun, and 900 µs of work: still the pause's
    assert (st.overruns, st.overruns_off_cpu) == (2, 2)
    tick(work_us=100)  # back on time
    assert (st.overruns, st.overruns_off_cpu) == (2, 2)
    tick(work_us=1300)  # our own work ran past the deadline
    assert (st.overruns, st.overruns_off_cpu) == (3, 2)
    tick(work_us=100)
    tick(work_us=400, chosen_wait_us=800)  # a chosen wait is ours, not the host's
    assert (st.overruns, st.overruns_off_cpu) == (4, 2) and len(st.spans) == 1
    tick(work_us=100)  # late by our own overrun: nothing of it is credited
    assert st.overruns == 4
    tick(work_us=1100, pause_us=300)  # off CPU, but the work alone would have overrun too
    assert (st.overruns, st.overruns_off_cpu) == (5, 2)
    s = st.summary(0.001)
    assert (s["overruns"], s["overruns_off_cpu"]) == (st.overruns, 2)
    assert s["off_cpu"]["ticks_over_span"] == len(s["off_cpu"]["spans"]) == 2
    # the work a pause leaves behind (frames queued meanwhile): the overruns right after a
    # 2.5 ms pause's are its own too, for 3 + 1 ticks at most; a tick on time ends that
    for _ in range(3):
        tick(work_us=100)
    n, off = st.overruns, st.overruns_off_cpu
    tick(work_us=100, pause_us=2500)
    tick(work_us=1050)
    tick(work_us=1050)
    assert (st.overruns - n, st.overruns_off_cpu - off) == (3, 3)
    for _ in range(6):  # a loop whose own work runs over every period: no pause explains that
        tick(work_us=1050)
    assert (st.overruns - n, st.overruns_off_cpu - off) == (9, 5)
    tick(work_us=100)
    tick(work_us=100)
    tick(work_us=1300)  # after a tick on time: its own again
    assert (st.overruns - n, st.overruns_off_cpu - off) == (10, 5)
    assert s["off_cpu"]["max_us"] >= 1500 and "off CPU 2" in format_stats("tcu", s)


@pytest.mark.parametrize("cost_us", [10, 60])
def test_idle_work_runs_one_item_at_a_time_and_keeps_the_deadline(monkeypatch, cost_us):
    """Idle work is called again at once while it has something to do, never within spin +
    margin of the deadline, and an item that fits in that window never makes the tick late."""
    import dbc.node.loop as loopmod
    fake = _FakeTime()
    monkeypatch.setattr(loopmod, "time", fake)
    loop = RtLoop(0.001, spin_s=50e-6, idle_margin_s=30e-6)
    loop.start(t0_ns=1_000_000)  # the first deadline 1 ms ahead
    items, starts = [1] * 40, []

    def idle():
        if not items:
            return 0
        starts.append(fake.ns)
        items.pop()
        fake.ns += cost_us * 1000
        return 1

    k = loop.wait(idle)
    deadline = loop.deadline_ns(k)
    assert k == 0 and loop.stats.skipped == 0
    assert all(deadline - t > 80_000 for t in starts)  # spin 50 + margin 30 µs
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert max(gaps) <= (cost_us + 10) * 1000  # no sleep while there is work
    if items:  # stopped only because the next item would start inside spin + margin
        assert starts[-1] + (cost_us + 10) * 1000 > deadline - 80_000
    assert len(starts) == (40 if cost_us == 10 else len(starts)) and len(starts) >= 10
    assert 0 <= loop.late_ns <= 2_000  # the spin ends on the deadline (1 µs clock reads)
    assert loop.idle_ns >= len(starts) * cost_us * 1000


def test_idle_work_sends_deferred_frames_first_then_receives_one_frame_a_call():
    from dbc.node.polling import Drain, IdleWork
    import can
    bus = can.Bus(interface="virtual", channel="idle-work-test", receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel="idle-work-test")
    try:
        got = []
        idle = IdleWork(bus, Drain(bus), got.append)
        for i in range(2):
            peer.send(can.Message(arbitration_id=0x10 + i, data=b"", is_extended_id=False))
        idle.defer(can.Message(arbitration_id=0x20 + i, data=b"", is_extended_id=False) for i in range(3))
        assert [idle() for _ in range(3)] == [1, 1, 1] and got == []  # the deferred frames go first
        assert [m.arbitration_id for m in (peer.recv(1), peer.recv(1), peer.recv(1))] == [0x20, 0x21, 0x22]
        assert idle() == 1 and [m.arbitration_id for m in got] == [0x10]  # then one frame a call
        assert idle() == 1 and idle() == 0 and [m.arbitration_id for m in got] == [0x10, 0x11]
        idle.defer(can.Message(arbitration_id=0x30, data=b"", is_extended_id=False) for _ in range(2))
        idle.flush()  # the next tick sends what is left, all of it
        assert idle() == 0 and peer.recv(1).arbitration_id == 0x30 and peer.recv(1).arbitration_id == 0x30
    finally:
        bus.shutdown()
        peer.shutdown()


def test_loop_stats_summary_keys_and_capacity():
    st = LoopStats(capacity=3)
    for v in (1000, 2000, 3000, 4000):  # ns; the fourth is past the preallocated capacity
        st.lateness.add(v)
    st.compute.add(10)
    s = st.summary(0.001)
    assert set(s["wake_lateness_us"]) == {"p50", "p99", "p99_9", "max"}
    assert set(s["compute_us"]) == {"p50", "p99", "max"}
    assert st.lateness.n == 3 and st.lateness.lost == 1 and s["wake_lateness_us"]["max"] == 3.0


def _run(args):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=60)


def test_bad_bus_is_one_line():
    r = _run(["tcu.runner", "--interface", "nosuchbus", "--channel", "x"])
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "nosuchbus" in r.stderr


def test_bad_phase_is_one_line():
    r = _run(["tcu.runner", "--phase-us", "1500", "--interface", "virtual", "--channel", "phase-test"])
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0
    assert "--phase-us" in r.stderr and "1500" in r.stderr


def test_bad_scenario_is_one_line():
    r = _run(["hil_scripts.cli", "run", "--scenario", "no_such_scenario", "--out", "/tmp/x-none"])
    assert r.returncode == 2 and "Traceback" not in r.stderr and "no_such_scenario" in r.stderr
    r = _run(["plant_emulator.runner", "--scenario", "no_such_scenario"])
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_running_clock_leaves_out_the_time_the_node_did_not_run():
    """A node that skipped deadlines (it did not run) does not blame its peer for the frames
    missing over that time: its running clock stands still for them, from the moment the
    pause is over, before the loop has counted the skipped deadlines."""
    from dbc.node.loop import RunningClock
    loop = RtLoop(0.001)
    loop.start(t0_ns=5_000_000_000)  # tick 0 due at 5.000 s
    clock = RunningClock(loop)
    assert clock.now(5.0) == 5.0
    loop.k = 0  # working on tick 0; tick 1 due at 5.001
    assert clock.now(5.0015) == pytest.approx(5.0015)  # late, but within a period: no credit
    assert clock.now(5.0205) == pytest.approx(5.0015)  # a 20 ms pause, not yet counted by the loop
    loop.stats.skipped, loop.k = 19, 20  # the loop's next look: deadlines 1..19 skipped, tick 20
    assert clock.now(5.0205) == pytest.approx(5.0015)
    # E2E judged on it. Frame 1 at 5.0005; a 21 ms pause; frame 2 at 5.0225, judged as the
    # node wakes: 1 ms apart on the running clock, in time. Then the peer stops while our
    # loop ticks on (deadlines 22..26 met): frame 3 at 5.027 is 4.5 ms after frame 2, a
    # timeout (more than 3 periods and the half-period tolerance).
    from dbc.e2e import E2EMonitor, E2EProtector
    p, m = E2EProtector(26), E2EMonitor(26, 0.001)
    loop.stats.skipped, loop.k = 0, 0
    m.check(p.protect(bytes(8)), clock.now(5.0005))
    assert m.check(p.protect(bytes(8)), clock.now(5.0225)).value == "ok" and m.timeouts == 0
    loop.stats.skipped, loop.k = 21, 26
    assert clock.now(5.027) == pytest.approx(5.006)
    assert m.check(p.protect(bytes(8)), clock.now(5.027)).value == "ok" and m.timeouts == 1


def test_node_ignores_stop_signals_once_outputs_are_written():
    """Python's shutdown resets SIGTERM to its default action: the launcher's stop arriving
    then would turn a clean exit (outputs written) into exit code -15."""
    import argparse
    import signal
    from dbc.node.shell import run_node
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        seen = {}

        def body(_args, _wrap):
            seen["during"] = signal.getsignal(signal.SIGTERM)
            return 0
        assert run_node("x", argparse.ArgumentParser(), body, []) == 0
        assert seen["during"] is not signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        for s, h in saved.items():
            signal.signal(s, h)


def test_plant_outlasts_a_restarted_tcu():
    from hil_scripts.launch.supervisor import plant_max_duration_s
    from hil_scripts.faults.grammar import parse_kill
    plain = plant_max_duration_s(4.5)
    assert plain == pytest.approx(9.5)
    # restarted at 3.25 s, the new TCU runs 4.5 s from its own start: 7.75 s + its start-up
    assert plant_max_duration_s(4.5, parse_kill("tcu@3.25s", "restart")) >= 3.25 + 4.5 + 30.0


def test_tcu_powers_on_only_after_the_go_file(tmp_path):
    """tcu-hil run starts the nodes together; the TCU's first frame must wait for --go-file."""

    def run(go_exists: bool):
        go, stats = tmp_path / f"go{go_exists}", tmp_path / f"stats{go_exists}.json"
        if go_exists:
            go.touch()
        r = _run(["tcu.runner", "--interface", "virtual", "--channel", "go-test", "--no-rt", "--go-file", str(go),
                  "--start-timeout", "1", "--stats", str(stats)])
        sent = json.loads(stats.read_text())["frames"]["messages"].get("TCU_ValveCmd", {}).get("sent", 0)
        return r, sent
    r, sent = run(False)
    assert r.returncode == 2 and "no go file" in r.stderr and sent == 0
    r, sent = run(True)
    # powered on, no plant: the power-on command every 1 ms for the 1 s start timeout (a
    # period the host took is skipped, never caught up in a burst)
    assert r.returncode == 2 and "no valid PLANT_Speeds" in r.stderr and 500 <= sent <= 1001, sent


def test_harden_pins_helper_threads_and_shortens_the_gil_switch_interval():
    """A helper thread started before harden() (the TCU's DTC-memory writer) goes onto the
    loop's CPU, and a realtime process asks for the GIL back after 100 µs, not 5 ms: a helper
    holding the GIL on the other CPU, preempted there by the other node, would stall the loop."""
    code = textwrap.dedent("""
        import json, os, sys, threading
        from dbc.node.hardening import harden, cpus
        ev = threading.Event()
        t = threading.Thread(target=ev.wait, daemon=True); t.start()
        cpu = cpus()[-1]
        rt = harden("t", fifo_priority=None, cpu=cpu, lock_memory=False, dma_latency=False)
        before = sys.getswitchinterval()
        rt2 = harden("t", fifo_priority=1, cpu=cpu, lock_memory=False, dma_latency=False)
        print(json.dumps([sorted(os.sched_getaffinity(t.native_id)), cpu, before, sys.getswitchinterval(),
                          "gil_switch_interval_us" in rt, rt2.get("gil_switch_interval_us")]))
        ev.set()
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    aff, cpu, before, after, lockstep_has, rt_us = json.loads(done.stdout.strip().splitlines()[-1])
    assert aff == [cpu]
    assert before == 0.005 and not lockstep_has  # not realtime: Python's default kept
    assert after == pytest.approx(100e-6) and rt_us == pytest.approx(100.0)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_RCVBUFFORCE and rmem_max are Linux's")
def test_enlarge_receive_buffer_goes_past_rmem_max_as_root():
    """As root the buffer grows past net.core.rmem_max (SO_RCVBUFFORCE; Python's socket module
    has no constant for it, and SO_RCVBUF alone stopped at rmem_max: 425984 bytes on a stock
    kernel, the vcan0 guest's). Without the privilege it
    is rmem_max's (the kernel doubles what it grants)."""
    import os
    import socket
    import types

    from dbc.node.hardening import enlarge_receive_buffer
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    want = 4 * rmem_max
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        got = enlarge_receive_buffer(types.SimpleNamespace(socket=s), want)
    assert got == (2 * want if os.geteuid() == 0 else 2 * rmem_max), (got, want, rmem_max)


def test_first_deadline_is_the_phase_after_the_newest_speeds_never_in_the_past():
    """The loop's first tick: phase_us after the newest PLANT_Speeds' arrival; if that is
    past already (the TCU took longer to start), now, never a deadline in the past (a late
    first tick ran the next 2-8 over their deadlines) and never a period later (the plant's
    command timeout runs from the power-on command)."""
    from tcu.runner import first_deadline_ns
    now = 5_000_000_000
    assert first_deadline_ns(now, 50_000, 200_000) == now + 150_000
    assert first_deadline_ns(now, 200_000, 200_000) == now
    assert first_deadline_ns(now, 700_000, 200_000) == now
    assert first_deadline_ns(now, 0, 200_000) == now + 200_000
