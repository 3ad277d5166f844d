"""`plant-emulator`: the plant process. Steps the plant at 1 ms, sends PLANT_Time,
PLANT_Powertrain (every 10th step), PLANT_Truth and PLANT_Speeds (last) for every step,
and applies TCU_ValveCmd.

It starts stepping when the TCU's first valid TCU_ValveCmd (the power-on command) arrives.

* ``realtime``: free-running 1 ms loop on absolute deadlines (tcu.rt). Each tick: publish the
  state, drain the receive queue, step 1 ms with the latest valid command; command timed out
  (no valid frame for 3 periods) -> valves de-energized (0 A), reported in PLANT_Truth.
* ``lockstep``: after publishing step k it waits for the TCU's step k (its TCU_Debug, the last
  frame of a TCU step), then steps with the latest valid command as of the TCU's step k-1 (the
  one-sample bus delay of `tcu-hil sim`). Timeouts run on virtual time (a frame per step), so
  a missing or invalid command frame still advances the plant (with the held command) and
  three in a row de-energize. If the wrapping fault bus kept step k's PLANT_Speeds off the
  wire, the TCU takes step k only on PLANT_Time of step k+1, so the plant waits for step k-1
  only (hil_scripts.injector).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields
from pathlib import Path

from dbc.bus import add_bus_arguments
from plant_emulator import Plant, load_scenario
from plant_emulator.plant import PlantOutputs, ValveCommand
from tcu.can_io import DEBUG, SAMPLE_S, SPEEDS, VALVE_CMD, PlantCanIO
from tcu.rt import LoopStats, RtLoop, drain, harden
from tcu.runner import StallCredit, StopFlag, open_node_bus, run_process, write_node_outputs

PROG = "plant-emulator"
_SKIP = {"energy"}
Y_FIELDS = tuple(f.name for f in fields(PlantOutputs) if f.name not in _SKIP)
LOG_COLUMNS = ("step", "wall_s", "cmd_a_a", "cmd_b_a", "deenergized") + Y_FIELDS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="nominal", help="scenario name (nominal, heavy, light) or TOML file")
    p.add_argument("--mode", default="realtime", choices=("realtime", "lockstep"))
    p.add_argument("--max-duration", type=float, default=60.0, help="stop after this many simulated seconds")
    p.add_argument("--log", type=Path, help="write the per-step log here (.npz)")
    p.add_argument("--stats", type=Path, help="write loop statistics and frame counters here (.json)")
    p.add_argument("--ready-file", type=Path, help="create this file once the bus is open")
    p.add_argument("--start-timeout", type=float, default=30.0, help="give up if no TCU_ValveCmd within this (s)")
    p.add_argument("--lockstep-timeout", type=float, default=10.0, help="lockstep: give up after this long without a command (s)")
    p.add_argument("--no-rt", action="store_true", help="do not request SCHED_FIFO/affinity/mlockall")
    p.add_argument("--cpu", type=int, help="pin the loop to this CPU (default: CPU 0)")
    p.add_argument("--timeout-periods", type=int, default=3)
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="wire fault on the frames this node sends (hil_scripts.faults); repeatable")
    p.add_argument("--fault-seed", type=int, default=0, help="seed of the fault injection")
    p.add_argument("--debug", action="store_true")
    add_bus_arguments(p)
    return p


class PlantProcess:
    def __init__(self, args, bus, params) -> None:
        self.args, self.bus = args, bus
        self.plant = Plant(params)
        self.io = PlantCanIO(timeout_periods=args.timeout_periods)
        self.stats = LoopStats()
        self.rows = {c: [] for c in LOG_COLUMNS}
        self.flag = StopFlag()
        self.cmd_id = self.io.side.codec.frame_id(VALVE_CMD)
        self.debug_id = self.io.side.codec.frame_id(DEBUG)
        self.speeds_id = self.io.side.codec.frame_id(SPEEDS)
        self.n_max = int(round(args.max_duration / SAMPLE_S))
        self.end_reason = "running"

    def publish(self, y: PlantOutputs, step: int, applied: ValveCommand, deen: bool, between=None) -> None:
        r = self.rows
        r["wall_s"].append(time.time())  # sample time of this step's sensor frames
        for i, f in enumerate(self.io.frames(y, step, deen)):
            self.bus.send(f)
            if i == 0 and between is not None:
                between()  # lockstep: after PLANT_Time, the TCU's late step (see run_lockstep)
        r["step"].append(step)
        r["cmd_a_a"].append(applied.valve_a_current_a)
        r["cmd_b_a"].append(applied.valve_b_current_a)
        r["deenergized"].append(deen)
        for name in Y_FIELDS:
            r[name].append(getattr(y, name))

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

    def _speeds_on_wire(self) -> int:
        wire = getattr(self.bus, "wire_count", None)  # hil_scripts.injector.FaultBus
        return wire(self.speeds_id) if wire else self.io.counters.sent[SPEEDS]

    def run_lockstep(self) -> None:
        latest = self.wait_power_on(lambda: 0.0)
        if latest is None:
            self.end_reason = f"signal {self.flag.signal}"
            return
        k = 0
        n0 = self._speeds_on_wire()
        self.publish(self.plant.outputs(), 0, latest, False)
        speeds_sent = self._speeds_on_wire() > n0
        after = {-1: latest}  # TCU step -> latest valid command as of its TCU_Debug
        st = {"n_debug": 0, "latest": latest}  # TCU steps seen (TCU_Debug frames)

        def wait_tcu(need: int, now: float) -> bool:
            last = time.monotonic()
            while st["n_debug"] < need:
                if self.flag.stop:
                    return False
                frame = self.bus.recv(0.2)
                if frame is None:
                    if time.monotonic() - last > self.args.lockstep_timeout:
                        raise TimeoutError(f"lockstep: no TCU step {need - 1} within {self.args.lockstep_timeout:g} s")
                    continue
                last = time.monotonic()
                cmd = self.io.receive(frame, now)
                if cmd is not None:
                    st["latest"] = cmd
                if frame.arbitration_id == self.debug_id and not frame.is_extended_id:
                    after[st["n_debug"]] = st["latest"]
                    st["n_debug"] += 1
            return True

        while not self.flag.stop and k < self.n_max:
            now = (k + 1) * SAMPLE_S
            # step k's speeds on the wire: wait for the TCU's step k. If not, the TCU takes step k
            # on our next PLANT_Time: we wait for it right after sending that (publish below),
            # so the frame order stays reproducible.
            if speeds_sent and not wait_tcu(k + 1, now):
                break
            t0 = time.perf_counter_ns()
            self.stats.ticks += 1
            deen = self.io.timed_out(now)
            applied = ValveCommand(0.0, 0.0) if deen else after.pop(k - 1, st["latest"])
            y = self.plant.step(applied, SAMPLE_S)
            k += 1
            n0 = self._speeds_on_wire()
            late = None if speeds_sent else (lambda n=k, t=now: wait_tcu(n, t))
            self.publish(y, k, applied, deen, between=late)
            speeds_sent = self._speeds_on_wire() > n0
            self.stats.compute_ns.append(time.perf_counter_ns() - t0)
        self.end_reason = f"signal {self.flag.signal}" if self.flag.stop else "max duration"

    def run_realtime(self) -> None:
        if self.wait_power_on(time.monotonic) is None:
            self.end_reason = f"signal {self.flag.signal}"
            return
        loop = RtLoop(SAMPLE_S, stats=self.stats)
        loop.start()
        io, plant = self.io, self.plant
        y, step = plant.outputs(), 0
        applied, deen = io.command(time.monotonic())
        stall = StallCredit(loop)
        while not self.flag.stop and step < self.n_max:
            k = loop.wait()
            if k > step:  # ticks were skipped: catch the physics up (not the bus)
                y = plant.step(applied, (k - step) * SAMPLE_S)
                step = k
            self.publish(y, step, applied, deen)
            now = time.monotonic()
            drain(self.bus, lambda f: io.receive(f, now))
            applied, deen = io.command(now - stall.update(io.last_rx_ts))
            y = plant.step(applied, SAMPLE_S)
            step += 1
            loop.done()
        self.end_reason = f"signal {self.flag.signal}" if self.flag.stop else "max duration"

    def write(self, rt: dict) -> None:
        loop = self.stats.summary(SAMPLE_S if self.args.mode == "realtime" else None)
        loop["mode"] = self.args.mode
        loop["rt"] = {k: v for k, v in rt.items() if not k.startswith("_")}
        rep = {"loop": loop, "frames": self.io.report(), "end_reason": self.end_reason}
        if hasattr(self.bus, "report"):
            rep["injected"] = self.bus.report()  # hil_scripts.injector.FaultBus
        write_node_outputs(PROG, self.args, self.rows, rep)


def main(argv: list[str] | None = None) -> int:
    return run_process(PROG, build_parser().parse_args(argv), _main)


def _main(args) -> int:
    params = load_scenario(args.scenario)
    bus, desc = open_node_bus(args, "PLANT")
    print(f"{PROG}: bus {desc}; scenario {params.name}; mode {args.mode}", file=sys.stderr, flush=True)
    proc = PlantProcess(args, bus, params)
    rt = {}
    try:
        if args.mode == "realtime" and not args.no_rt:
            rt = harden(PROG, fifo_priority=70, cpu=args.cpu if args.cpu is not None else 0)
        else:
            rt = harden(PROG, fifo_priority=None, lock_memory=False, dma_latency=False)
        if args.ready_file:
            args.ready_file.touch()
        if args.mode == "lockstep":
            proc.run_lockstep()
        else:
            proc.run_realtime()
    finally:
        proc.write(rt)
        bus.shutdown()
    print(f"{PROG}: end: {proc.end_reason}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
