"""Trace replay: the recorded plant frames through the TCU logic, offline, and the commands it
computes against the recorded TCU frames.

The receive path is the TCU process's own (tcu.can_io.TcuCanIO: E2E checks, timeouts, the
TcuInputs it builds) and the logic is tcu.logic.TcuLogic; this module only re-does the
loop of tcu.runner.Tcu around them:

* ``lockstep`` (trace with virtual timestamps = PLANT_Time.SimTime, as `tcu-hil run --mode
  lockstep` records): exactly tcu.runner's ``run_lockstep``: the power-on command, then every
  frame the TCU's receive filter passes (DBC frames not sent by the TCU) into
  ``TcuCanIO.receive`` at now = k ms, and one logic step per PLANT_Speeds frame at
  t = k ms. This reproduces the process bit for bit: replaying a lockstep trace with the
  calibration and controller it ran with gives identical TCU_ValveCmd/TCU_Debug/TCU_Status
  payloads.
* ``realtime`` (wall-clock timestamps): the process's tick times are not on the bus; each
  recorded TCU_ValveCmd marks a tick, the plant frames recorded before it are the ones
  received at that tick, now = the command's timestamp, k from its time since the first
  tick. An approximation (the recorder's receive order is not the TCU's).

The replay is open loop: the plant frames are the recorded ones, whatever the replayed
commands are. With a changed calibration the result shows how the commands would have
differed at the first moments, not how the shift would have gone.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import can
import numpy as np

from dbc.bus import receive_filters
from tcu.calibration import Calibration
from tcu.can_io import DEBUG, SAMPLE_S, SPEEDS, STATUS, TIME, VALVE_CMD, TcuCanIO
from tcu.logic import TcuLogic
from tcu.phases import ControllerKind

from .trace import Trace

COMMAND_SIGNALS = ("ValveA_Current", "ValveB_Current")
DEBUG_SIGNALS = ("SlipRef", "SlipError", "PressureB_Est", "PressureB_Des", "IntegralState")
STATUS_SIGNALS = ("ShiftPhase", "CurrentGear", "TargetGear")


def _passes(filters, msg: can.Message) -> bool:
    """python-can's can_filters semantics (BusABC._matches_filters)."""
    for f in filters:
        if "extended" in f and f["extended"] != msg.is_extended_id:
            continue
        if (msg.arbitration_id & f["can_mask"]) == (f["can_id"] & f["can_mask"]):
            return True
    return False


def detect_mode(trace: Trace, db) -> str:
    """lockstep if the frame timestamps are the plant's SimTime (virtual clock), else realtime."""
    tid = db.get_message_by_name("PLANT_Time")
    for m in trace.frames[:200]:
        if m.arbitration_id == tid.frame_id and not m.is_extended_id and len(m.data) == tid.length:
            try:
                sim = float(tid.decode(bytes(m.data))["SimTime"])
            except Exception:
                continue
            return "lockstep" if abs(float(m.timestamp) - sim) < 1e-4 else "realtime"
    return "realtime"


@dataclass
class Steps:
    """Per step: decoded signal values of one side's TCU frames (NaN when no frame)."""
    n: int
    values: dict[str, np.ndarray] = field(default_factory=dict)
    payload: list[bytes | None] = field(default_factory=list)  # TCU_ValveCmd payload per step

    @classmethod
    def empty(cls, n):
        names = COMMAND_SIGNALS + DEBUG_SIGNALS + STATUS_SIGNALS
        return cls(n, {s: np.full(n, np.nan) for s in names}, [None] * n)

    def has(self, db_msgs, i: int, msg: can.Message) -> bool:
        """Slot i already holds a frame of msg's message."""
        m = db_msgs.get(msg.arbitration_id)
        if m is None or not 0 <= i < self.n:
            return True
        if m.name == VALVE_CMD:
            return self.payload[i] is not None
        names = [sg.name for sg in m.signals if sg.name in self.values]
        return not names or not np.isnan(self.values[names[0]][i])

    def put(self, db_msgs, i: int, msg: can.Message):
        if not 0 <= i < self.n:
            return
        m = db_msgs.get(msg.arbitration_id)
        if m is None or msg.is_extended_id or len(msg.data) != m.length:
            return
        try:
            sig = m.decode(bytes(msg.data), decode_choices=False)
        except Exception:
            return
        for k, v in sig.items():
            if k in self.values:
                self.values[k][i] = float(v)
        if m.name == VALVE_CMD:
            self.payload[i] = bytes(msg.data)


@dataclass
class ReplayResult:
    mode: str
    controller: str
    calibration: str
    t_s: np.ndarray  # step times (index 0: the power-on command, t = first step - 1 ms)
    recorded: Steps
    replayed: Steps
    steps: int

    def report(self) -> dict:
        names = COMMAND_SIGNALS + DEBUG_SIGNALS + STATUS_SIGNALS
        out = {"mode": self.mode, "controller": self.controller, "calibration": self.calibration,
               "steps_replayed": self.steps, "max_abs_diff": {}, "compared_samples": {},
               "first_divergence_by_signal_s": {}}
        first = None
        for s in names:
            a, b = self.recorded.values[s], self.replayed.values[s]
            both = np.isfinite(a) & np.isfinite(b)
            d = np.abs(a - b)
            out["compared_samples"][s] = int(both.sum())
            out["max_abs_diff"][s] = float(d[both].max()) if both.any() else None
            hit = np.flatnonzero(both & (d > 1e-9))
            t_div = float(self.t_s[hit[0]]) if len(hit) else None
            out["first_divergence_by_signal_s"][s] = t_div
            if s in COMMAND_SIGNALS and t_div is not None:
                first = t_div if first is None else min(first, t_div)
        out["first_divergence_s"] = first
        pr, pp = self.recorded.payload, self.replayed.payload
        pairs = [(x, y) for x, y in zip(pr, pp) if x is not None and y is not None]
        out["valve_cmd_frames_compared"] = len(pairs)
        out["valve_cmd_frames_identical"] = sum(x == y for x, y in pairs)
        out["recorded_steps_without_replay"] = int(sum(x is not None and y is None for x, y in zip(pr, pp)))
        out["replayed_steps_without_record"] = int(sum(x is None and y is not None for x, y in zip(pr, pp)))
        out["identical"] = bool(first is None and all(
            v in (None, 0.0) for v in out["max_abs_diff"].values()))
        out["definitions"] = {
            "max_abs_diff": "max |recorded - replayed| per signal over the steps present in both, in physical "
                            "units at the DBC's resolution (both sides decoded from frame payloads)",
            "first_divergence_s": "time of the first step where a command signal (ValveA/B_Current) differs; "
                                  "null when none",
            "open loop": "the plant frames are the recorded ones; the plant does not react to replayed commands",
        }
        return out


def replay(trace: Trace, cal: Calibration, controller: ControllerKind, db, *, mode: str = "auto",
           timeout_periods: int = 3) -> ReplayResult:
    if mode == "auto":
        mode = detect_mode(trace, db)
    speeds_id = db.get_message_by_name(SPEEDS).frame_id
    own = {db.get_message_by_name(n).frame_id for n in (VALVE_CMD, DEBUG, STATUS)}
    filters = receive_filters("TCU", db)
    by_id = {m.frame_id: m for m in db.messages}
    frames = trace.frames
    n_speeds = sum(1 for m in frames if m.arbitration_id == speeds_id and not m.is_extended_id)
    time_id = db.get_message_by_name(TIME).frame_id
    n_steps = max(n_speeds, sum(1 for m in frames if m.arbitration_id == time_id and not m.is_extended_id))
    logic = TcuLogic(cal, controller)
    io = TcuCanIO(controller, timeout_periods=timeout_periods, start_s=0.0 if mode == "lockstep" else None,
                  valve_max_a=cal.valve.current_max_a, valve_min_a=cal.valve.current_min_a)
    if mode == "lockstep":
        n = n_steps + 1  # slot 0: power-on command; slot k+1: step k
        rec, rep = Steps.empty(n), Steps.empty(n)
        rep.put(by_id, 0, io.command_frame(cal.shift.hold_a_current_a, 0.0))  # Tcu.power_on
        k = 0
        on_time = set()  # slots of steps taken on PLANT_Time (their PLANT_Speeds was lost)
        for msg in frames:
            if not msg.is_extended_id and msg.arbitration_id in own:
                # k = slot of the last step (0 before the first). The plant does not wait for
                # the answer to a step taken on PLANT_Time, so that answer may reach the trace
                # after the next step's PLANT_Speeds: it belongs to the slot that lacks it.
                slot = k - 1 if k - 1 in on_time and not rec.has(by_id, k - 1, msg) else k
                rec.put(by_id, slot, msg)
                continue
            if not _passes(filters, msg):
                continue
            now = k * SAMPLE_S
            name = io.receive(msg, now)
            if name == TIME and io.latest.sim_step > k:
                # tcu.runner.Tcu.run_lockstep: the speeds frame of step k never came (a fault on
                # the wire): step k now, on the step boundary, without it
                while io.latest.sim_step > k:
                    _lockstep_step(logic, io, k, k * SAMPLE_S, rep, by_id)
                    k += 1
                    on_time.add(k)
                continue
            if msg.arbitration_id != speeds_id or msg.is_extended_id:
                continue
            _lockstep_step(logic, io, k, now, rep, by_id)
            k += 1
        t = (np.arange(n) - 1) * SAMPLE_S
        return ReplayResult(mode, controller.label, cal.source, t, rec, rep, k)
    return _replay_realtime(frames, io, logic, cal, controller, own, filters, by_id, speeds_id)


def _lockstep_step(logic, io, k: int, now: float, rep, by_id) -> None:
    """tcu.runner.Tcu.step, lockstep branch: one step at t = k ms, its frames into slot k+1."""
    out = logic.step(io.inputs(k * SAMPLE_S, now))
    for f in io.output_frames(out, k, now, loop_overruns=0, loop_time_max_us=0.0):
        rep.put(by_id, k + 1, f)


def _replay_realtime(frames, io, logic, cal, controller, own, filters, by_id, speeds_id) -> ReplayResult:
    valve_id = next(i for i, m in by_id.items() if m.name == VALVE_CMD)
    t0 = float(frames[0].timestamp or 0.0)
    n = sum(1 for m in frames if m.arbitration_id == valve_id and not m.is_extended_id)
    rec, rep = Steps.empty(max(n, 1)), Steps.empty(max(n, 1))
    times = np.full(max(n, 1), np.nan)
    rep.put(by_id, 0, io.command_frame(cal.shift.hold_a_current_a, 0.0))  # Tcu.power_on
    slot = -1  # slot of the last recorded TCU_ValveCmd; 0 = the power-on command
    started, t_first = False, None
    pending: list[can.Message] = []
    for msg in frames:
        ts = float(msg.timestamp or 0.0) - t0
        if not msg.is_extended_id and msg.arbitration_id == valve_id:
            slot += 1
            times[slot] = ts
            rec.put(by_id, slot, msg)
            if slot == 0 or not started:
                continue
            # a tick of tcu.runner.Tcu.run_realtime: drain the queue at `now`, step, send
            t_first = ts if t_first is None else t_first
            k = int(round((ts - t_first) / SAMPLE_S))
            for f in pending:
                io.receive(f, ts)
            pending.clear()
            out = logic.step(io.inputs(k * SAMPLE_S, ts))
            for f in io.output_frames(out, k, ts):
                rep.put(by_id, slot, f)
            continue
        if not msg.is_extended_id and msg.arbitration_id in own:
            rec.put(by_id, slot, msg)  # TCU_Debug/TCU_Status follow their tick's command
            continue
        if not _passes(filters, msg):
            continue
        if not started:  # Tcu.wait_first_speeds
            started = io.receive(msg, ts) == SPEEDS
        else:
            pending.append(msg)
    return ReplayResult("realtime", controller.label, cal.source, times, rec, rep, max(slot, 0))
