"""`tcu`: the TCU process. Reads PLANT_* frames, runs TcuLogic, sends TCU_ValveCmd + TCU_Debug
every step and TCU_Status every 10th.

Modes:
* ``realtime``: fixed 1 ms loop on absolute deadlines (tcu.rt). Each tick: drain the receive
  queue (E2E check, counters), timeouts, step the logic at t = tick * 1 ms, send.
* ``lockstep``: virtual time. One step per received PLANT_Speeds frame (valid or not), at
  t = k * 1 ms with k counted here; E2E timeouts run on that virtual clock. A step whose
  PLANT_Speeds never came (a fault on the wire) is taken when the next step's PLANT_Time
  arrives. The plant does the rest of the handshake (it waits for our TCU_Debug, sent last
  in each step, before advancing).

At start the TCU sends one power-on TCU_ValveCmd (brake A held, clutch B empty: the logic's
initial state); the plant starts stepping when it arrives. The run ends after the shift
(``--after-shift`` s in 2nd gear, as `tcu-hil sim`), at ``--max-duration``, or on
SIGINT/SIGTERM; the per-step log (npz) and statistics (json) are written on every exit path.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

import numpy as np

from dbc.bus import add_bus_arguments, open_bus
from tcu.calibration import load_calibration
from tcu.can_io import SAMPLE_S, SPEEDS, TIME, TcuCanIO
from tcu.logic import TcuLogic
from tcu.phases import ControllerKind, ShiftPhase
from tcu.rt import LoopStats, RtLoop, drain, enlarge_receive_buffer, format_stats, harden

PROG = "tcu"
LOG_COLUMNS = ("t_s", "sample_step", "cmd_wall_s", "valve_a_current_a", "valve_b_current_a", "phase", "gear",
               "target_gear", "slip_ref_rad_s", "slip_error_rad_s", "pressure_b_est_kpa", "pressure_b_des_kpa",
               "integral_state", "speeds_valid", "in_slip_rad_s", "in_turbine_speed_rad_s")


def set_parent_death_signal(sig: int = signal.SIGTERM) -> None:
    """Linux: get `sig` when the parent dies (no orphans if the launcher is killed)."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(sig))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class StallCredit:
    """Time this process itself did not run (deadlines its loop skipped), credited to the
    frame timeouts until the peer's next frame arrives. When the whole machine pauses (a VM
    host pause of 1-26 ms), the peer stopped too: frames it could not send are not a peer
    fault. A peer that really stops is still detected after the timeout of our own running
    time. The stall itself stays visible in the loop statistics (skipped deadlines)."""

    def __init__(self, loop) -> None:
        self.loop = loop
        self._skipped = loop.stats.skipped
        self._seen = None
        self.credit_s = 0.0

    def update(self, peer_marker) -> float:
        """Call once per tick after draining; peer_marker changes when a new frame came."""
        skipped = self.loop.stats.skipped
        if skipped > self._skipped:
            self.credit_s += (skipped - self._skipped) * self.loop.period_ns / 1e9
            self._skipped = skipped
        if peer_marker != self._seen:
            self._seen = peer_marker
            self.credit_s = 0.0
        return self.credit_s


def open_node_bus(args, node: str):
    """The node's bus: opened as the command line says, receive buffer enlarged, and wrapped
    in the fault injector when --fault was given."""
    bus, desc = open_bus(args, node=node)
    enlarge_receive_buffer(bus)
    if args.fault:
        from hil_scripts.injector import wrap_bus
        bus = wrap_bus(bus, args.fault, node, args.fault_seed, args.mode)
    return bus, desc


def write_node_outputs(prog: str, args, rows: dict, rep: dict) -> None:
    """Per-step log (.npz, columns cut to a common length), statistics (.json), one summary
    line block on stderr: what every node leaves behind, also on SIGTERM."""
    if args.log:
        n = min(len(v) for v in rows.values())
        np.savez(args.log, **{c: np.asarray(v[:n], dtype=float) for c, v in rows.items()})
    if args.stats:
        args.stats.write_text(json.dumps(rep, indent=2) + "\n")
    print(format_stats(prog, rep["loop"]), file=sys.stderr, flush=True)


def run_process(prog: str, args, body) -> int:
    """Entry point shared by the node processes (tcu, plant-emulator): die with the parent,
    one error line on bad input or an unusable bus (traceback only with --debug), 130 on
    Ctrl-C."""
    set_parent_death_signal()
    try:
        return body(args)
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError, TimeoutError) as exc:
        if getattr(args, "debug", False):
            raise
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        # Outputs are written. Python's shutdown puts SIGTERM back to its default action, so
        # the launcher's stop arriving now would turn this clean exit into -15: ignore it.
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)


class StopFlag:
    def __init__(self) -> None:
        self.stop = False
        self.signal: int | None = None
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._handler)

    def _handler(self, signum, _frame) -> None:
        self.stop = True
        self.signal = signum


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--controller", default="ofb-int", choices=("sf", "ofb", "ofb-int"))
    p.add_argument("--calibration", help="TCU calibration TOML (default: the shipped one)")
    p.add_argument("--mode", default="realtime", choices=("realtime", "lockstep"))
    p.add_argument("--max-duration", type=float, default=12.0, help="stop after this many seconds of TCU time")
    p.add_argument("--after-shift", type=float, default=0.6,
                   help="stop this long after the shift completed (negative: run to --max-duration)")
    p.add_argument("--log", type=Path, help="write the per-step log here (.npz)")
    p.add_argument("--stats", type=Path, help="write loop statistics and frame counters here (.json)")
    p.add_argument("--ready-file", type=Path, help="create this file once the bus is open")
    p.add_argument("--go-file", type=Path,
                   help="power on only once this file exists (a launcher that starts the nodes together "
                        "creates it when the plant and the recorder listen)")
    p.add_argument("--start-timeout", type=float, default=30.0, help="give up if no PLANT_Speeds within this (s)")
    p.add_argument("--lockstep-timeout", type=float, default=10.0, help="lockstep: give up after this long without frames (s)")
    p.add_argument("--no-rt", action="store_true", help="do not request SCHED_FIFO/affinity/mlockall/cpu_dma_latency")
    p.add_argument("--cpu", type=int, help="pin the loop to this CPU (default: the last one)")
    p.add_argument("--phase-us", type=float, default=300.0,
                   help="realtime: tick this long after the plant's sample is sent (default 300 us)")
    p.add_argument("--timeout-periods", type=int, default=3, help="E2E timeout in cycle times (default 3)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="wire fault on the frames this node sends (hil_scripts.faults); repeatable")
    p.add_argument("--fault-seed", type=int, default=0, help="seed of the fault injection")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    add_bus_arguments(p)
    return p


class Tcu:
    def __init__(self, args, bus, cal) -> None:
        self.args, self.bus, self.cal = args, bus, cal
        self.kind = ControllerKind.parse(args.controller)
        self.logic = TcuLogic(cal, self.kind)
        start = 0.0 if args.mode == "lockstep" else None  # realtime: waits for the first frame
        self.io = TcuCanIO(self.kind, timeout_periods=args.timeout_periods, start_s=start,
                           valve_max_a=cal.valve.current_max_a, valve_min_a=cal.valve.current_min_a)
        self.stats = LoopStats()
        self.rows = {c: [] for c in LOG_COLUMNS}
        self.done_at: int | None = None
        self.shift_completed = False
        self.end_reason = "running"
        self.flag = StopFlag()
        self.speeds_id = self.io.side.codec.frame_id(SPEEDS)
        self.n_after = None if args.after_shift < 0 else int(round(args.after_shift / SAMPLE_S))
        self.n_max = int(round(args.max_duration / SAMPLE_S))
        self._tmax_ns = 0

    def send(self, frames) -> None:
        for f in frames:
            self.bus.send(f)

    def wait_go(self) -> bool:
        """Wait for --go-file (False: stopped by a signal meanwhile)."""
        go = self.args.go_file
        t_end = time.monotonic() + self.args.start_timeout
        while go is not None and not go.exists():
            if self.flag.stop:
                return False
            if time.monotonic() > t_end:
                raise TimeoutError(f"no go file {go} within {self.args.start_timeout:g} s of start")
            time.sleep(0.005)
        return True

    def power_on(self) -> None:
        self.send([self.io.command_frame(self.cal.shift.hold_a_current_a, 0.0)])

    def step(self, k: int, now_s: float, overruns: int = 0) -> bool:
        """One control step at t = k ms; returns False when the run is over (nothing sent)."""
        io = self.io
        inp = io.inputs(k * SAMPLE_S, now_s)
        out = self.logic.step(inp)
        if io.latest.speeds_rx_ts:
            self.stats.sensor_age_ns.append(int((time.time() - io.latest.speeds_rx_ts) * 1e9))
        r = self.rows
        r["t_s"].append(k * SAMPLE_S)
        r["sample_step"].append(k if self.args.mode == "lockstep" else io.latest.speeds_step)
        r["valve_a_current_a"].append(out.valve_a_current_a)
        r["valve_b_current_a"].append(out.valve_b_current_a)
        r["phase"].append(int(out.shift_phase))
        r["gear"].append(out.current_gear)
        r["target_gear"].append(out.target_gear)
        r["slip_ref_rad_s"].append(out.slip_ref_rad_s)
        r["slip_error_rad_s"].append(out.slip_error_rad_s)
        r["pressure_b_est_kpa"].append(out.pressure_b_est_kpa)
        r["pressure_b_des_kpa"].append(out.pressure_b_des_kpa)
        r["integral_state"].append(out.integral_state)
        r["speeds_valid"].append(inp.speeds_valid)
        r["in_slip_rad_s"].append(inp.clutch_b_slip_rad_s)
        r["in_turbine_speed_rad_s"].append(inp.turbine_speed_rad_s)
        if self.done_at is None and out.current_gear == 2 and out.shift_phase is ShiftPhase.IDLE:
            self.done_at = k
            self.shift_completed = True
        if self.n_after is not None and self.done_at is not None and k - self.done_at >= self.n_after:
            r["cmd_wall_s"].append(float("nan"))
            self.end_reason = "shift completed"
            return False
        if k >= self.n_max:
            r["cmd_wall_s"].append(float("nan"))
            self.end_reason = "max duration"
            return False
        # Lockstep: LoopTimeMax is wall time, the one thing that would differ between two
        # runs; it is sent as 0 there (the figures are in the statistics).
        tmax_us = 0.0 if self.args.mode == "lockstep" else self._tmax_ns / 1000.0
        frames = io.output_frames(out, k, now_s, loop_overruns=overruns, loop_time_max_us=tmax_us)
        if len(frames) > 2:
            self._tmax_ns = 0
        if self.args.mode == "lockstep":
            # TCU_Debug last: it releases the plant's next step, so every frame of this step
            # is on the bus before any of the next one (a reproducible frame order). Not the
            # command: a fault on TCU_ValveCmd must not stall the handshake.
            frames = [frames[0], *frames[2:], frames[1]]
        self.send(frames)
        r["cmd_wall_s"].append(time.time())
        return True

    def run_lockstep(self) -> None:
        k, last = 0, time.monotonic()
        while not self.flag.stop:
            frame = self.bus.recv(0.2)
            if frame is None:
                if time.monotonic() - last > self.args.lockstep_timeout:
                    raise TimeoutError(f"lockstep: no frame from the plant for {self.args.lockstep_timeout:g} s "
                                       f"(waiting for PLANT_Speeds of step {k})")
                continue
            last = time.monotonic()
            now = k * SAMPLE_S
            name = self.io.receive(frame, now)
            if name == TIME and self.io.latest.sim_step > k:
                # the speeds frame of step k never came (fault on the wire): step k now, on the
                # step boundary, without it (the timeouts see the gap)
                while self.io.latest.sim_step > k:
                    if not self._lockstep_tick(k, k * SAMPLE_S):
                        return
                    k += 1
                continue
            if frame.arbitration_id != self.speeds_id or frame.is_extended_id:
                continue
            if not self._lockstep_tick(k, now):
                return
            k += 1
        self.end_reason = f"signal {self.flag.signal}"

    def _lockstep_tick(self, k: int, now: float) -> bool:
        t0 = time.perf_counter_ns()
        self.stats.ticks += 1
        go = self.step(k, now)
        dt = time.perf_counter_ns() - t0
        self.stats.compute_ns.append(dt)
        self._tmax_ns = max(self._tmax_ns, dt)
        return go

    def wait_first_speeds(self) -> bool:
        t_end = time.monotonic() + self.args.start_timeout
        while not self.flag.stop:
            left = t_end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no valid PLANT_Speeds within {self.args.start_timeout:g} s of start "
                                   "(is the plant running on this bus?)")
            frame = self.bus.recv(min(left, 0.2))
            if frame is not None and self.io.receive(frame, time.monotonic()) == SPEEDS:
                return frame
        return None

    def run_realtime(self) -> None:
        first = self.wait_first_speeds()
        if first is None:
            self.end_reason = f"signal {self.flag.signal}"
            return
        loop = RtLoop(SAMPLE_S, stats=self.stats)
        # Phase: tick `--phase-us` after the plant publishes (its frames go out at its
        # deadlines). The command then reaches the plant before its next tick, which applies
        # it from the next step: the one-sample delay of `tcu-hil sim`. Without a phase the
        # two free-running loops may tick on the same edge and see samples twice or not at all.
        age_ns = int((time.time() - first.timestamp) * 1e9) if first.timestamp else 0
        loop.start(time.monotonic_ns() - max(age_ns, 0) + int(self.args.phase_us * 1000))
        io = self.io
        target_ns = int(self.args.phase_us * 1000)
        last_step = None
        stall = StallCredit(loop)
        while not self.flag.stop:
            k = loop.wait()
            now = time.monotonic()
            woke_wall = time.time()
            drain(self.bus, lambda f: io.receive(f, now))
            judge = now - stall.update(io.latest.speeds_step)
            # Keep the phase: the plant's publish time moves with its load (a late tick
            # publishes late), and a TCU tick that drifts onto the plant's edge sees samples
            # twice or not at all and doubles the loop delay. Nudge our deadlines (at most
            # 20 us per tick) so that a fresh PLANT_Speeds is phase_us old when we wake.
            ts, st = io.latest.speeds_rx_ts, io.latest.speeds_step
            if ts and st != last_step:
                err_ns = int((woke_wall - ts) * 1e9) - target_ns
                loop.t0_ns -= max(-20_000, min(20_000, err_ns // 8))
                last_step = st
            go = self.step(k, judge, loop.stats.overruns)
            dt = loop.done()
            self._tmax_ns = max(self._tmax_ns, dt)
            if not go:
                return
        self.end_reason = f"signal {self.flag.signal}"

    def report(self, rt_applied: dict) -> dict:
        loop = self.stats.summary(SAMPLE_S if self.args.mode == "realtime" else None)
        loop["mode"] = self.args.mode
        loop["rt"] = {k: v for k, v in rt_applied.items() if not k.startswith("_")}
        rep = {"loop": loop, "frames": self.io.report(), "shift_completed": self.shift_completed,
               "end_reason": self.end_reason, "controller": self.kind.label,
               "calibration": self.cal.source}
        if hasattr(self.bus, "report"):
            rep["injected"] = self.bus.report()  # hil_scripts.injector.FaultBus
        return rep

    def write(self, rt_applied: dict) -> dict:
        rep = self.report(rt_applied)
        write_node_outputs(PROG, self.args, self.rows, rep)
        return rep


def main(argv: list[str] | None = None) -> int:
    return run_process(PROG, build_parser().parse_args(argv), _main)


def _main(args) -> int:
    cal = load_calibration(args.calibration)
    bus, desc = open_node_bus(args, "TCU")
    print(f"{PROG}: bus {desc}; controller {args.controller}; mode {args.mode}", file=sys.stderr, flush=True)
    tcu = Tcu(args, bus, cal)
    rt = {}
    try:
        if args.mode == "realtime" and not args.no_rt:
            ncpu = len(os_cpus()) if os_cpus() else 1
            rt = harden(PROG, fifo_priority=80, cpu=args.cpu if args.cpu is not None else max(ncpu - 1, 0))
        else:
            rt = harden(PROG, fifo_priority=None, lock_memory=False, dma_latency=False)
        if args.ready_file:
            args.ready_file.touch()
        if tcu.wait_go():
            tcu.power_on()
            tcu.run_lockstep() if args.mode == "lockstep" else tcu.run_realtime()
        else:
            tcu.end_reason = f"signal {tcu.flag.signal}"
    finally:
        tcu.write(rt)
        bus.shutdown()
    print(f"{PROG}: end: {tcu.end_reason}; shift completed: {tcu.shift_completed}", file=sys.stderr, flush=True)
    return 0


def os_cpus():
    import os
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


if __name__ == "__main__":
    sys.exit(main())
