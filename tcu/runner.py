"""`tcu`: the TCU process. Reads PLANT_* frames, runs the TCU logic (tcu.node), sends
TCU_ValveCmd + TCU_Debug every step and TCU_Status every 10th.

Modes:
* ``realtime``: fixed 1 ms loop on absolute deadlines (dbc.node.loop). Each tick: take what
  is left in the receive queue (frames are received between ticks), judge timeouts, step the
  logic at t = tick * 1 ms, send TCU_ValveCmd, log; TCU_Debug and TCU_Status follow in the
  idle time after the tick (docs/timing.md).
* ``lockstep``: virtual time, one step per PLANT_Speeds frame (tcu.node has the rules). The
  plant does the rest of the handshake: it waits for our TCU_Debug before advancing.

Diagnostics (UDS on ISO-TP, tcu.diag, docs/diagnostics.md): requests on 0x7E1/0x7DF are
answered in the idle time after the tick (lockstep: after each step), the DTC memory is kept
in ``--nvm``. XCP (tcu.xcp, docs/xcp.md): commands on 0x7F0 the same way, DTOs on 0x7F1.

At start the TCU compiles (or loads from its cache) the logic, then, once the ``--go-file``
exists, sends the power-on TCU_ValveCmd (brake A held, clutch B empty): once in lockstep,
every period in realtime until the plant's first PLANT_Speeds; the plant starts stepping
when the first arrives. The run ends after the shift (``--after-shift`` s in 2nd gear), at
``--max-duration``, or on SIGINT/SIGTERM; the per-step log (npz) and statistics (json) are
written on every exit path.
"""
from __future__ import annotations

import argparse
import select
import sys
import time
from pathlib import Path

from dbc.messages import DIAG_FUNCTIONAL, DIAG_PHYSICAL, SAMPLE_S, XCP_COMMAND
from dbc.node.hardening import GcWatch, allowed_cpu, harden
from dbc.node.polling import LOCKSTEP_SPIN_S, Drain, IdleWork, recv_soon
from dbc.node.loop import LoopStats, RtLoop, RunningClock
from dbc.node.shell import (StopFlag, add_node_arguments, check_node_arguments, node_secoc_key, open_node_bus,
                            run_node, wait_for_file, write_outputs)
from dbc.profiles import get_profile

from . import core
from .calibration import load_calibration
from .shift_schedule import load_shift_schedule
from .tcu_frames import tcu_receives
from .node import SampleAge, TcuNode, breakdown_us
from .phases import CONTROLLERS, ControllerKind

PROG = "tcu"


def first_deadline_ns(now_ns: int, age_ns: int, phase_ns: int) -> int:
    """The loop's first deadline: ``phase_ns`` after the arrival of the newest PLANT_Speeds
    (``age_ns`` ago), or now if that is past. A first tick that starts late has no idle time
    before the second: its review frames and the frames that queued meanwhile fall into the
    second tick, which then overruns too (measured: the first 2-8 ticks of a run over their
    deadlines, the loop's whole overrun budget). Not a period later either: the power-on
    command is the last the plant has, and its timeout runs. Ticking later than the phase
    asks is safe (the sample is there); the nudging below brings the phase back."""
    return max(now_ns, now_ns - age_ns + phase_ns)


def nvm_path(args) -> Path:
    if args.nvm is not None:
        return args.nvm
    return (args.stats.parent if args.stats else Path.cwd()) / "dtc_memory.json"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--controller", default="ofb-int", choices=CONTROLLERS)
    p.add_argument("--calibration", help="TCU calibration TOML (default: the shipped one)")
    p.add_argument("--after-shift", type=float, default=0.6,
                   help="stop this long after the shift completed (negative: run to --max-duration)")
    p.add_argument("--go-file", type=Path,
                   help="power on only once this file exists (a launcher that starts the nodes together "
                        "creates it when the plant and the recorder listen)")
    p.add_argument("--phase-us", type=float, default=None,
                   help="realtime: tick this long after the plant's PLANT_Speeds arrives (default: the "
                        "bus profile's, 200 us; fd-secoc 300 us)")
    p.add_argument("--sample-wait-us", type=float, default=300.0,
                   help="realtime: when the tick finds no new PLANT_Speeds, wait this long for it (default "
                        "300 us; once per gap: a plant that stopped costs one waited tick)")
    p.add_argument("--driver", action="store_true",
                   help="the bus carries DRIVER_Demand (pedal, brake, selector; docs/architecture.md): take the "
                        "driver's demand from it (default: the bus of before that frame, pedal = ThrottlePos)")
    p.add_argument("--shift-schedule", type=Path, metavar="FILE",
                   help="shift schedule TOML (default: the shipped one; docs/shift-schedule.md)")
    p.add_argument("--nvm", type=Path,
                   help="the DTC memory's file (default: dtc_memory.json beside --stats, else in the current "
                        "directory); it survives a restart of the TCU")
    add_node_arguments(p, max_duration_s=12.0, default_cpu="the last one",
                       start_help="give up if no PLANT_Speeds within this (s)")
    return p


class TcuProcess:
    def __init__(self, args, bus, cal, secoc_key=None, schedule=None) -> None:
        self.args, self.bus = args, bus
        self.node = TcuNode(cal, args.controller, mode=args.mode, timeout_periods=args.timeout_periods,
                            max_duration_s=args.max_duration, after_shift_s=args.after_shift,
                            diagnostics=True, nvm_path=nvm_path(args), profile=args.bus_profile,
                            secoc_key=secoc_key, xcp=True, driver=args.driver, schedule=schedule)
        self.stats = LoopStats(self.node.n_max + 1000)
        self.flag = StopFlag()
        self.gc = None  # GcWatch, from the power-on
        self.sample_waits = self.sample_waits_found = 0  # realtime: ticks that waited for a late sample
        self._tmax_ns = 0
        # realtime: how long after PLANT_Speeds' arrival the tick comes (the profile's default)
        self.phase_us = args.phase_us if args.phase_us is not None else get_profile(args.bus_profile).tcu_phase_us

    def send(self, frames) -> None:
        for f in frames:
            self.bus.send(f)

    # --- lockstep -----------------------------------------------------------------------
    def run_lockstep(self) -> None:
        node, a = self.node, self.args
        last = time.monotonic()
        t_first = None
        if node.diag is not None:
            node.diag.start()
        while not self.flag.stop:
            frame = recv_soon(self.bus, LOCKSTEP_SPIN_S, 0.2)
            if frame is None:
                if time.monotonic() - last > a.lockstep_timeout:
                    raise TimeoutError(f"lockstep: no frame from the plant for {a.lockstep_timeout:g} s "
                                       f"(waiting for PLANT_Speeds of step {node.k_next})")
                continue
            last = time.monotonic()
            for k in node.lockstep_steps(frame):
                t_first = t_first or time.perf_counter()
                t0 = time.perf_counter_ns()
                self.stats.ticks += 1
                if not node.compute(k, k * SAMPLE_S):
                    self.stepping_s = time.perf_counter() - t_first
                    return
                # LoopTimeMax is wall time, the one thing that would differ between two
                # lockstep runs: it is sent as 0 there (the figures are in the statistics).
                cmd_wall = None
                for f in node.frames(k, k * SAMPLE_S):
                    self.bus.send(f)
                    cmd_wall = cmd_wall or time.time()
                node.note("cmd_wall_s", cmd_wall)
                dt = time.perf_counter_ns() - t0
                self.stats.compute.add(dt)
                node.diag_work_after_step(self.bus.send)
        self.node.end_reason = f"signal {self.flag.signal}"

    # --- realtime -----------------------------------------------------------------------
    def wait_first_speeds(self):
        """Wait for the plant's first PLANT_Speeds, sending the power-on command every period
        meanwhile: a command is cyclic from power-on, and the plant's timeout of it runs from
        the first one (the plant takes 1-2 ms to start; one command, then silence until the
        first tick, came within a millisecond of that timeout)."""
        t_end = time.monotonic() + self.args.start_timeout
        next_cmd = time.monotonic() + SAMPLE_S
        while not self.flag.stop:
            now = time.monotonic()
            left = t_end - now
            if left <= 0:
                raise TimeoutError(f"no valid PLANT_Speeds within {self.args.start_timeout:g} s of start "
                                   "(is the plant running on this bus?)")
            if now >= next_cmd:
                self.send(self.node.power_on_frames())
                next_cmd += SAMPLE_S * (int((now - next_cmd) / SAMPLE_S) + 1)  # a lost period: skipped
                continue
            frame = self.bus.recv(min(left, next_cmd - now))
            if frame is not None and self.node.receive(frame, time.monotonic()) == "PLANT_Speeds":
                return frame
        return None

    def run_realtime(self) -> None:
        first = self.wait_first_speeds()
        if first is None:
            self.node.end_reason = f"signal {self.flag.signal}"
            return
        node, io, bus = self.node, self.node.io, self.bus
        if node.diag is not None:
            node.diag.start()
        loop = RtLoop(SAMPLE_S, stats=self.stats)
        # Phase: tick `--phase-us` after the plant publishes (its frames go out at its
        # deadlines). The command then reaches the plant before its next tick, which applies
        # it from the next step: the one-sample delay of `tcu-hil sim`. Without a phase the
        # two free-running loops may tick on the same edge and see samples twice or not at all.
        # Phase from the newest sample: take what queued up while the TCU started (its first
        # PLANT_Speeds may be milliseconds old), so the first ticks neither drain a backlog
        # nor wait for samples until the nudging below has moved the phase into place.
        drain = Drain(bus)
        drain(lambda f: node.receive(f, time.monotonic()))
        newest = io.latest.speeds_rx_ts or first.timestamp
        age_ns = int((time.time() - newest) * 1e9) if newest else 0
        target_ns = int(self.phase_us * 1000)
        loop.start(first_deadline_ns(time.monotonic_ns(), max(age_ns, 0), target_ns))
        last_step = None
        used_ts, expecting = None, False  # the PLANT_Speeds in use (its receive time)
        sample_age = SampleAge()  # steps between the speeds in use and the tick's own
        wait_ns = int(self.args.sample_wait_us * 1000)
        mono_ns = time.monotonic_ns
        clock = RunningClock(loop)
        pc = time.perf_counter_ns
        self.stepping_t0 = time.perf_counter()
        mono = time.monotonic

        def receive_now(f):  # a frame taken as it arrives, judged on our running time
            node.receive(f, clock.now(mono()))

        codec = node.io.io.codec
        codec_ns, secoc_ns = codec.spent_ns, codec.secoc_spent_ns  # per ms: since the last row
        # The tick sends the command; this step's review frames (TCU_Debug, TCU_Status) go
        # out in the idle time right after it, so that they never delay the command or the
        # next tick.
        # ... and the diagnostics (ISO-TP, the UDS server) take what idle time is left after
        # those and the received frames, one item at a time (tcu.diag.diagnostics)
        send, k_now = bus.send, lambda: node.k_next * SAMPLE_S
        idle = IdleWork(bus, drain, receive_now, extra=lambda: node.diag_work(send, k_now()))
        going = True
        while not self.flag.stop:
            k = loop.wait(idle, drain.fd)
            now = clock.now(mono())  # what is left in the queue, and the timeouts, judged now
            woke_wall = time.time()
            t0, secoc_t0 = pc(), codec.secoc_spent_ns
            idle.flush()  # what the idle time had no room for (rare): before this step's
            tf = pc()
            drain(lambda f: node.receive(f, now))
            waited = False
            if expecting and io.latest.speeds_rx_ts == used_ts:
                # The sample of this step is late: a VM pause stops both nodes, and the plant,
                # waking with us, publishes a few tens of µs after. Wait a bounded time rather
                # than step on the old sample; a plant that stopped costs one such wait.
                waited = True
                wait_end = mono_ns() + wait_ns
                while io.latest.speeds_rx_ts == used_ts and (left := wait_end - mono_ns()) > 0:
                    if drain.fd is not None:
                        t_s = mono_ns()
                        select.select((drain.fd,), (), (), left / 1e9)
                        loop.waited(min(mono_ns() - t_s, left))  # our own sleep, not time off the CPU
                    drain(receive_now)
                self.sample_waits += 1
                self.sample_waits_found += io.latest.speeds_rx_ts != used_ts
                now = clock.now(mono())
            t1 = pc()
            # Keep the phase: the plant's publish time moves with its load (a late tick
            # publishes late), and a TCU tick that drifts onto the plant's edge sees samples
            # twice or not at all and doubles the loop delay. Nudge our deadlines (at most
            # 20 us per tick) so that a fresh PLANT_Speeds is phase_us old when we wake.
            ts, st = io.latest.speeds_rx_ts, io.latest.speeds_step
            expecting = ts != used_ts  # fresh: wait for the next one if it is late; stale: don't
            used_ts = ts
            if ts and st != last_step and not waited:
                err_ns = int((woke_wall - ts) * 1e9) - target_ns
                loop.t0_ns -= max(-20_000, min(20_000, err_ns // 8))
                last_step = st
            if ts:  # sensor age at use: PLANT_Speeds' kernel receive time -> the logic step
                self.stats.sensor_age.add(int((time.time() - ts) * 1e9))
            node.loop_overruns = loop.stats.overruns
            going = node.compute(k, now, sample_age(k, st) * SAMPLE_S)
            t2 = pc()
            if going:
                frames = node.frames(k, now, loop_overruns=loop.stats.overruns,
                                     loop_time_max_us=self._tmax_ns / 1000.0)
                bus.send(next(frames))  # TCU_ValveCmd
                idle.defer(frames)
                node.note("cmd_wall_s", time.time())
                if io.status_due(k):
                    self._tmax_ns = 0  # LoopTimeMax: the longest tick since the last TCU_Status
            t3, secoc_t1 = pc(), codec.secoc_spent_ns
            node.note("rx_us", (t1 - tf) / 1e3)
            node.note("idle_us", loop.idle_ns / 1e3)
            node.note("late_us", loop.late_ns / 1e3)
            node.note("logic_us", (t2 - t1) / 1e3)
            node.note("tx_us", ((t3 - t2) + (tf - t0)) / 1e3)
            node.note("log_us", (pc() - t3) / 1e3)
            node.note("codec_us", (codec.spent_ns - codec_ns) / 1e3)
            node.note("secoc_us", (codec.secoc_spent_ns - secoc_ns) / 1e3)
            node.note("secoc_tick_us", (secoc_t1 - secoc_t0) / 1e3)
            codec_ns, secoc_ns = codec.spent_ns, codec.secoc_spent_ns
            self._tmax_ns = max(self._tmax_ns, loop.done())
            if not going:
                break
        idle.flush()  # the last step's review frames: every step's frames complete on the wire
        if going:
            self.node.end_reason = f"signal {self.flag.signal}"

    def report(self, rt_applied: dict) -> dict:
        loop = self.stats.summary(SAMPLE_S if self.args.mode == "realtime" else None)
        loop["mode"] = self.args.mode
        loop["rt"] = {k: v for k, v in rt_applied.items() if not k.startswith("_")}
        loop["breakdown_us"] = breakdown_us(self.node.log)
        loop["gc"] = self.gc.report() if self.gc else None
        if self.args.mode == "realtime":
            loop["sample_waits"] = {"ticks": self.sample_waits, "sample_came": self.sample_waits_found}
            loop["phase_us"] = self.phase_us
        stepping = getattr(self, "stepping_s", None)
        if stepping:  # lockstep: simulated seconds per wall second of stepping
            loop["realtime_factor"] = round(self.stats.ticks * SAMPLE_S / stepping, 3)
        rep = {"loop": loop, **self.node.report()}
        inj = getattr(self.bus, "injection_report", None)
        if callable(inj):
            rep["injected"] = inj()
        return rep


def main(argv: list[str] | None = None, wrap_bus=None) -> int:
    return run_node(PROG, build_parser(), _main, argv, wrap_bus)


def _main(args, wrap_bus) -> int:
    check_node_arguments(args)
    if args.phase_us is not None and not 0.0 <= args.phase_us < SAMPLE_S * 1e6:
        raise ValueError(f"--phase-us: expected 0 to {SAMPLE_S * 1e6:g} us (within a period), got {args.phase_us:g}")
    cal = load_calibration(args.calibration)
    schedule = load_shift_schedule(args.shift_schedule, cal)
    key = node_secoc_key(args)
    core.warm_up()  # compiled (or loaded from the cache) before the bus opens: never in a tick
    profile = get_profile(args.bus_profile)
    receives = tcu_receives(ControllerKind.parse(args.controller), profile.database(), args.driver) + (
        DIAG_PHYSICAL, DIAG_FUNCTIONAL, XCP_COMMAND)
    bus, desc = open_node_bus(args, "TCU", receives, wrap_bus)
    print(f"{PROG}: bus {desc}; profile {profile.name}; controller {args.controller}; mode {args.mode}",
          file=sys.stderr, flush=True)
    tcu = TcuProcess(args, bus, cal, key, schedule)
    rt = {}
    try:
        if args.mode == "realtime" and not args.no_rt:
            rt = harden(PROG, fifo_priority=80, cpu=args.cpu if args.cpu is not None else allowed_cpu(-1))
        else:
            rt = harden(PROG, fifo_priority=None, lock_memory=False, dma_latency=False)
        if args.ready_file:
            args.ready_file.touch()
        if wait_for_file(args.go_file, args.start_timeout, tcu.flag, "go file"):
            tcu.gc = GcWatch()
            tcu.send(tcu.node.power_on_frames())
            tcu.run_lockstep() if args.mode == "lockstep" else tcu.run_realtime()
        else:
            tcu.node.end_reason = f"signal {tcu.flag.signal}"
    finally:
        if tcu.node.diag is not None:
            tcu.node.diag.close()  # the DTC memory's last state to its file
        write_outputs(PROG, args, tcu.node.log, tcu.report(rt))
        bus.shutdown()
    print(f"{PROG}: end: {tcu.node.end_reason}; shift completed: {tcu.node.shift_completed}",
          file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
