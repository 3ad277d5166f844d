"""`plant-emulator`: the plant process. Steps the plant at 1 ms, sends PLANT_Time,
PLANT_Speeds, PLANT_Powertrain (every 10th step) and PLANT_Truth for every step, and applies
TCU_ValveCmd.

It compiles (or loads from its cache) the model before the bus opens, and starts stepping
when the TCU's first valid TCU_ValveCmd (the power-on command) arrives.

* ``realtime``: free-running 1 ms loop on absolute deadlines (dbc.node.loop). Each tick:
  take the latest valid command (frames are received between ticks), send PLANT_Time and
  PLANT_Speeds, step 1 ms with the command, and leave PLANT_Powertrain/PLANT_Truth to the
  idle time after the tick (docs/timing.md); command timed out (no valid frame for 3 periods) -> valves de-energized (0 A), reported in
  PLANT_Truth. Deadlines the loop skipped (the process did not run) are caught up in the
  physics with the command held, not on the bus.
* ``lockstep``: the handshake of plant_emulator.lockstep (after publishing step k it waits
  for the TCU's step k, then steps with the latest valid command as of the TCU's step k-1:
  the one-sample bus delay of `tcu-hil sim`); this module only feeds it the frames received.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


from dbc.messages import SAMPLE_S, SPEEDS
from dbc.node.hardening import GcWatch, allowed_cpu, harden
from dbc.node.polling import LOCKSTEP_SPIN_S, Drain, IdleWork, recv_soon
from dbc.node.loop import LoopStats, RtLoop, RunningClock
from dbc.node.shell import (StopFlag, add_node_arguments, check_node_arguments, last_frame_on_wire, node_secoc_key,
                            open_node_bus, run_node, write_outputs)
from dbc.profiles import get_profile
from dbc.node.ticklog import TickLog, breakdown_us

from . import core
from .plant_frames import PlantCanIO, plant_receives
from .lockstep import LockstepPlant
from .plant import Plant, ValveCommand
from .scenario import load_scenario
from .cycle import load_cycle, shipped_cycles
from .driver_model import CyclePlant

PROG = "plant-emulator"
LOG_COLUMNS = ("step", "wall_s", "cmd_a_a", "cmd_b_a", "deenergized") + core.OUTPUT_FIELDS + (
    "rx_us", "model_us", "tx_us", "log_us", "idle_us", "late_us", "codec_us", "secoc_us", "secoc_tick_us")
_N0 = 5  # the outputs' first column in the log
_RX, _MODEL, _TX, _LOG, _IDLE, _LATE, _CODEC, _SECOC, _SECOC_TICK = (
    LOG_COLUMNS.index(c) for c in ("rx_us", "model_us", "tx_us", "log_us", "idle_us", "late_us", "codec_us",
                                   "secoc_us", "secoc_tick_us"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="nominal", help="scenario name (nominal, heavy, light) or TOML file")
    add_node_arguments(p, max_duration_s=60.0, default_cpu="CPU 0",
                       start_help="give up if no TCU_ValveCmd within this (s)")
    p.add_argument("--driver", action="store_true",
                   help="act as the driver node too: send DRIVER_Demand every 10 ms (the scenario's throttle as "
                        "the pedal, no brake, selector D; docs/architecture.md)")
    p.add_argument("--cycle", metavar="NAME|FILE",
                   help="drive a drive cycle (a shipped one: " + ", ".join(shipped_cycles()) + "; or a CSV file "
                        "time_s,speed_kmh[,grade_deg]) with the driver model, as the driver node (implies "
                        "--driver; docs/drive-cycles.md)")
    p.add_argument("--secoc-epoch-file", type=Path, metavar="FILE",
                   help="SecOC: the plant's boot counter (read, incremented and written at start: a "
                        "restarted plant's freshness values stay ahead of its earlier ones; default: epoch 0)")
    return p


def next_epoch(path: Path | None) -> int:
    """The plant's SecOC epoch for this boot (docs/secoc.md): one more than the file says."""
    if path is None:
        return 0
    try:
        prev = int(path.read_text().strip()) if path.exists() else -1
    except (OSError, ValueError):
        raise ValueError(f"--secoc-epoch-file {path}: expected an integer, got an unreadable file") from None
    epoch = (prev + 1) % 256
    path.write_text(f"{epoch}\n")
    return epoch


class PlantProcess:
    def __init__(self, args, bus, params, secoc_key=None, epoch: int = 0, cycle=None) -> None:
        self.args, self.bus = args, bus
        # a drive cycle: the plant with the driver model in it (plant_emulator.driver_model)
        self.plant = CyclePlant(params, cycle) if cycle is not None else Plant(params)
        self.profile = get_profile(args.bus_profile)
        self.io = PlantCanIO(timeout_periods=args.timeout_periods, db=self.profile.database(),
                             secoc_key=secoc_key, secoc_epoch=epoch, driver=args.driver or cycle is not None)
        self.n_max = int(round(args.max_duration / SAMPLE_S))
        self.stats = LoopStats(self.n_max + 1000)
        self.log = TickLog(LOG_COLUMNS, self.n_max + 2)
        self.flag = StopFlag()
        self.marker_id = self.io.io.codec.frame_id(self.profile.step_marker)
        self.marker_needs_auth = self.profile.marker_is_command and self.io.cmd_verifier is not None
        self.speeds_id = self.io.io.codec.frame_id(SPEEDS)
        self.end_reason = "running"
        self._row = None
        self.gc = GcWatch()

    def publish(self, step: int, applied: ValveCommand, deen: bool):
        """Realtime: send this step's PLANT_Time and PLANT_Speeds, log it, and return the rest
        of the step's frames (PLANT_Powertrain, PLANT_Truth) to send in the idle time after
        the model's step."""
        y = self.plant.y
        r = self._row = self.log.next_row()
        frames = self.io.frames(y, step, deen, speeds_early=True)
        for f in frames:  # PLANT_Time when it is due, then PLANT_Speeds
            if f.arbitration_id == self.speeds_id:
                r[1] = time.time()  # wall time of this step's sensor frame: its send
            self.bus.send(f)
            if f.arbitration_id == self.speeds_id:
                break
        r[0] = step
        r[2] = applied.valve_a_current_a
        r[3] = applied.valve_b_current_a
        r[4] = 1.0 if deen else 0.0
        r[_N0:_N0 + core.N_OUT] = y
        return frames

    def wait_power_on(self, now_fn) -> ValveCommand | None:
        t_end = time.monotonic() + self.args.start_timeout
        while not self.flag.stop:
            left = t_end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no valid TCU_ValveCmd within {self.args.start_timeout:g} s of start "
                                   "(is the TCU running on this bus?)")
            frame = self.bus.recv(min(left, 0.2))
            if frame is not None and (cmd := self.io.receive(frame, now_fn())) is not None:
                return cmd
        return None

    def _speeds_went_out(self) -> bool:
        return last_frame_on_wire(self.bus, self.speeds_id)  # a wrapping bus may hold some back

    def _log_row(self, step: int, applied: ValveCommand, deen: bool) -> None:
        """This step's log row (lockstep: its frames go out now)."""
        r = self._row = self.log.next_row()
        r[0], r[1] = step, time.time()  # wall time of this step's frames
        r[2], r[3] = applied.valve_a_current_a, applied.valve_b_current_a
        r[4] = 1.0 if deen else 0.0
        r[_N0:_N0 + core.N_OUT] = self.plant.y

    def run_lockstep(self) -> None:
        latest = self.wait_power_on(lambda: 0.0)
        if latest is None:
            self.end_reason = f"signal {self.flag.signal}"
            return
        ls = LockstepPlant(self.plant, self.io, send=self.bus.send, speeds_went_out=self._speeds_went_out,
                           marker_id=self.marker_id, marker_needs_auth=self.marker_needs_auth, log=self._log_row,
                           n_max=self.n_max)
        pc = time.perf_counter_ns
        t0 = pc()
        need = ls.start(latest)
        while need is not None:
            self.stats.compute.add(pc() - t0)  # the plant's own work since it last waited
            last = time.monotonic()
            while ls.markers < need and not self.flag.stop:
                frame = recv_soon(self.bus, LOCKSTEP_SPIN_S, 0.2)
                if frame is None:
                    if time.monotonic() - last > self.args.lockstep_timeout:
                        raise TimeoutError(f"lockstep: no TCU step {need - 1} within {self.args.lockstep_timeout:g} s")
                    continue
                last = time.monotonic()
                ls.take(frame)
            if self.flag.stop:
                break
            t0 = pc()
            need = ls.go_on()
        self.stats.ticks = ls.k
        self.end_reason = f"signal {self.flag.signal}" if self.flag.stop else "max duration"

    def run_realtime(self) -> None:
        if self.wait_power_on(time.monotonic) is None:
            self.end_reason = f"signal {self.flag.signal}"
            return
        loop = RtLoop(SAMPLE_S, stats=self.stats)
        loop.start()
        io, plant, bus, pc = self.io, self.plant, self.bus, time.perf_counter_ns
        step = 0
        clock = RunningClock(loop)
        mono = time.monotonic
        applied, deen = io.command(clock.now(mono()))

        def receive_now(f):  # a frame taken as it arrives, judged on our running time
            io.receive(f, clock.now(mono()))

        drain = Drain(bus)
        idle = IdleWork(bus, drain, receive_now)  # and this step's frames after PLANT_Speeds
        codec = io.io.codec
        codec_ns, secoc_ns = codec.spent_ns, codec.secoc_spent_ns  # per ms: since the last row

        while not self.flag.stop and step < self.n_max:
            k = loop.wait(idle, drain.fd)
            t0, secoc_t0 = pc(), codec.secoc_spent_ns
            idle.flush()  # what the idle time had no room for (rare)
            tf = pc()
            # commands arrive between ticks (idle); take what came since the last look
            now = clock.now(mono())
            drain(receive_now)
            cmd, cmd_deen = io.command(now)
            t1 = pc()
            if k > step:  # ticks were skipped: catch the physics up (not the bus), command held
                plant.step_raw(applied.valve_a_current_a, applied.valve_b_current_a, (k - step) * SAMPLE_S)
                step = k
            t2 = pc()
            idle.defer(self.publish(step, applied, deen))  # this step's state and the command that led to it
            t3 = pc()
            applied, deen = cmd, cmd_deen
            plant.step_raw(applied.valve_a_current_a, applied.valve_b_current_a, SAMPLE_S)
            step += 1
            io.expect_step(step)
            t4, secoc_t1 = pc(), codec.secoc_spent_ns
            r = self._row
            r[_RX] = (t1 - tf) / 1e3
            r[_MODEL] = ((t2 - t1) + (t4 - t3)) / 1e3
            r[_TX] = ((t3 - t2) + (tf - t0)) / 1e3
            r[_LOG] = (pc() - t4) / 1e3
            r[_IDLE] = loop.idle_ns / 1e3
            r[_LATE] = loop.late_ns / 1e3
            r[_CODEC] = (codec.spent_ns - codec_ns) / 1e3
            r[_SECOC] = (codec.secoc_spent_ns - secoc_ns) / 1e3
            r[_SECOC_TICK] = (secoc_t1 - secoc_t0) / 1e3
            codec_ns, secoc_ns = codec.spent_ns, codec.secoc_spent_ns
            loop.done()
        idle.flush()  # the last step's frames: every step complete on the wire
        self.end_reason = f"signal {self.flag.signal}" if self.flag.stop else "max duration"

    def report(self, rt: dict) -> dict:
        loop = self.stats.summary(SAMPLE_S if self.args.mode == "realtime" else None)
        loop["mode"] = self.args.mode
        loop["rt"] = {k: v for k, v in rt.items() if not k.startswith("_")}
        loop["breakdown_us"] = breakdown(self.log)
        loop["gc"] = self.gc.report()
        rep = {"loop": loop, "frames": self.io.report(), "end_reason": self.end_reason,
               "log_rows_lost": self.log.lost}
        inj = getattr(self.bus, "injection_report", None)
        if callable(inj):
            rep["injected"] = inj()
        return rep


def breakdown(log: TickLog) -> dict:
    """Where the ticks' time went (see dbc.node.ticklog.breakdown_us)."""
    return breakdown_us(log, ("rx", "model", "tx", "log"), within=("codec", "secoc", "secoc_tick"))


def main(argv: list[str] | None = None, wrap_bus=None) -> int:
    return run_node(PROG, build_parser(), _main, argv, wrap_bus)


def _main(args, wrap_bus) -> int:
    check_node_arguments(args)
    params = load_scenario(args.scenario)
    cycle = load_cycle(args.cycle) if args.cycle else None
    key = node_secoc_key(args)
    core.warm_up()  # compiled (or loaded from the cache) before the bus opens: never in a tick
    profile = get_profile(args.bus_profile)
    epoch = next_epoch(args.secoc_epoch_file) if key is not None else 0
    bus, desc = open_node_bus(args, "PLANT", plant_receives(args.mode, profile.step_marker), wrap_bus)
    print(f"{PROG}: bus {desc}; profile {profile.name}; scenario {params.name}; mode {args.mode}"
          + (f"; cycle {cycle.name} ({cycle.duration_s:g} s)" if cycle is not None else ""), file=sys.stderr, flush=True)
    proc = PlantProcess(args, bus, params, key, epoch, cycle)
    rt = {}
    try:
        if args.mode == "realtime" and not args.no_rt:
            rt = harden(PROG, fifo_priority=70, cpu=args.cpu if args.cpu is not None else allowed_cpu(0))
        else:
            rt = harden(PROG, fifo_priority=None, lock_memory=False, dma_latency=False)
        if args.ready_file:
            args.ready_file.touch()
        if args.mode == "lockstep":
            proc.run_lockstep()
        else:
            proc.run_realtime()
    finally:
        write_outputs(PROG, args, proc.log, proc.report(rt))
        bus.shutdown()
    print(f"{PROG}: end: {proc.end_reason}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
