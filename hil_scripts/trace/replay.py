"""Trace replay: the recorded plant frames through the TCU logic, offline, and the commands it
computes against the recorded TCU frames.

The TCU here is the process's own node (tcu.node.TcuNode: receive path, E2E checks,
timeouts, logic, frames); this module only feeds it the trace:

Any bus profile: the node runs on the trace's message set, and with the SecOC key it makes
the very MACs the process made (fd-secoc: byte-identical TCU_ValveCmd frames, MAC included).

* ``lockstep`` (trace with virtual timestamps = SimTime, as `tcu-hil run --mode
  lockstep` records): the power-on command, then every frame not sent by the TCU into
  ``TcuNode.lockstep_steps``, and the steps it makes due, exactly as tcu.runner does. This
  reproduces the process bit for bit: replaying a lockstep trace with the calibration and
  controller it ran with gives identical TCU_ValveCmd/TCU_Debug/TCU_Status payloads.
* ``realtime`` (wall-clock timestamps): the process's tick times are not on the bus; the
  TCU_ValveCmd frames before the first tick's (the last before the first TCU_Debug) are
  the power-on commands, each later one marks a tick, the plant frames recorded before it
  are the ones received at that tick, now = the command's timestamp, k from its time since
  the first tick. An approximation (the recorder's receive order is not the TCU's).

Diagnostic requests in the trace go to the node's UDS server as in the process, after each
step, so a calibration written over UDS takes effect in the replay where it did in the run.
The server's SecurityAccess seeds are taken from the trace's own seed responses (the tester's
keys were computed from those), its DTC memory starts empty, and its responses are counted,
not compared (they carry the DTC memory the run had on file).

The replay is open loop: the plant frames are the recorded ones, whatever the replayed
commands are. With a changed calibration the result shows how the commands would have
differed at the first moments, not how the shift would have gone.
"""
from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass, field

import can
import numpy as np
from cantools.database.errors import DecodeError

from dbc.bus import own_ids
from dbc.messages import DEBUG, SAMPLE_S, SPEEDS, STATUS, VALVE_CMD, carrier, diagnostic_ids, xcp_ids
from tcu.calibration import Calibration
from tcu.diag.transport import RESPONSE_ID
from tcu.node import TcuNode
from tcu.phases import ControllerKind

from hil_scripts.trace.isotp import reassemble
from hil_scripts.trace.reader import Trace


class RecordedSeeds(random.Random):
    """The SecurityAccess seeds the recorded TCU sent, in order, then random ones."""

    def __init__(self, seeds) -> None:
        super().__init__(0)
        self._seeds = deque(seeds)

    def getrandbits(self, k: int) -> int:
        return self._seeds.popleft() if self._seeds else super().getrandbits(k)


def recorded_seeds(frames) -> list[int]:
    return [int.from_bytes(p[2:6], "big") for _, kind, p in reassemble(frames)
            if kind == "response" and len(p) == 6 and p[:2] == b"\x67\x01" and p[2:6] != b"\x00" * 4]

COMMAND_SIGNALS = ("ValveA_Current", "ValveB_Current")
DEBUG_SIGNALS = ("SlipRef", "SlipError", "PressureB_Est", "PressureB_Des", "IntegralState")
STATUS_SIGNALS = ("ShiftPhase", "CurrentGear", "TargetGear")


def detect_mode(trace: Trace, db) -> str:
    """lockstep if the frame timestamps are the plant's SimTime (virtual clock), else realtime."""
    tid = db.get_message_by_name(carrier("SimTime", db))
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
    diagnostics: dict | None = None  # the UDS requests replayed (tcu.diag), when the trace has some
    received: dict | None = None  # the replayed node's receive counts (E2E, SecOC) of the recorded frames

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
        if self.diagnostics is not None:
            out["diagnostics"] = self.diagnostics
        if self.received is not None:
            out["received"] = self.received
        out["identical"] = bool(first is None and all(
            v in (None, 0.0) for v in out["max_abs_diff"].values()))
        out["definitions"] = {
            "max_abs_diff": "max |recorded - replayed| per signal over the steps present in both, in physical "
                            "units at the DBC's resolution (both sides decoded from frame payloads)",
            "first_divergence_s": "time of the first step where a command signal (ValveA/B_Current) differs; "
                                  "null when none",
            "open loop": "the plant frames are the recorded ones; the plant does not react to replayed commands",
            "received": "the replayed TCU's receive counts of the recorded plant frames: per message received, "
                        "e2e_rejected, secoc_rejected, ...; with SecOC its verifiers' verified/mac_errors/stale/...",
        }
        return out


def run_with_driver(frames, db) -> bool:
    """Whether the run's TCU took the driver's demand from the bus (tcu-hil run --driver): its
    TCU_Status reports the schedule's RequestedGear (>= 1), which a TCU without it leaves 0 (a
    trace of such a run, or one recorded before DRIVER_Demand existed: pedal = ThrottlePos)."""
    status = db.get_message_by_name(STATUS)
    for m in frames:
        if m.arbitration_id == status.frame_id and not m.is_extended_id and len(m.data) == status.length:
            try:
                if status.decode(bytes(m.data), decode_choices=False).get("RequestedGear", 0):
                    return True
            except (DecodeError, ValueError):  # a damaged frame tells nothing
                continue
    return False


def replay(trace: Trace, cal: Calibration, controller: ControllerKind, db, *, mode: str = "auto",
           timeout_periods: int = 3, profile=None, secoc_key: bytes | None = None) -> ReplayResult:
    """`db` is the message set of `profile` (default classic-1m); a profile with SecOC needs
    the run's key."""
    if mode == "auto":
        mode = detect_mode(trace, db)
    speeds_id = db.get_message_by_name(SPEEDS).frame_id
    own = own_ids("TCU", db)
    by_id = {m.frame_id: m for m in db.messages}
    frames = trace.frames
    n_speeds = sum(1 for m in frames if m.arbitration_id == speeds_id and not m.is_extended_id)
    time_id = db.get_message_by_name(carrier("SimTime", db)).frame_id
    n_steps = max(n_speeds, sum(1 for m in frames if m.arbitration_id == time_id and not m.is_extended_id))
    # a node that runs as long as the trace: no end of its own before it
    diag_ids = diagnostic_ids(db)
    has_diag = any(m.arbitration_id in diag_ids for m in frames)
    node = TcuNode(cal, controller, mode=mode, timeout_periods=timeout_periods,
                   max_duration_s=(max(n_steps, len(frames)) + 10) * SAMPLE_S, after_shift_s=-1.0,
                   diagnostics=has_diag, diag_rng=RecordedSeeds(recorded_seeds(frames)) if has_diag else None,
                   profile=profile, secoc_key=secoc_key,
                   xcp=any(m.arbitration_id in xcp_ids(db) for m in frames),  # the slave, as in the run
                   driver=run_with_driver(frames, db))
    replies: list[can.Message] = []
    if mode == "lockstep":
        n = n_steps + 1  # slot 0: power-on command; slot k+1: step k
        rec, rep = Steps.empty(n), Steps.empty(n)
        for f in node.power_on_frames():
            rep.put(by_id, 0, f)
        for msg in frames:
            k = node.k_next
            if not msg.is_extended_id and msg.arbitration_id in own:
                rec.put(by_id, _answer_slot(rec, rep, by_id, k, msg), msg)
                continue
            if msg.arbitration_id in diag_ids and k == 0:
                continue  # a request before the TCU's first step: the process dropped it too
            for j in node.lockstep_steps(msg):
                node.compute(j, j * SAMPLE_S)
                for f in node.frames(j, j * SAMPLE_S):
                    rep.put(by_id, j + 1, f)
                node.diag_work_after_step(replies.append)
        t = (np.arange(n) - 1) * SAMPLE_S
        return ReplayResult(mode, controller.label, cal.source, t, rec, rep, node.k_next,
                            _diag_report(node, frames, diag_ids, replies), _received(node))
    res = _replay_realtime(frames, node, own, by_id, diag_ids, replies)
    res.diagnostics = _diag_report(node, frames, diag_ids, replies)
    res.received = _received(node)
    return res


def _answer_slot(rec: Steps, rep: Steps, by_id, k: int, msg: can.Message) -> int:
    """The slot of a recorded TCU frame of a lockstep trace; k: the slot of the last step
    taken (0: the power-on command, before the first step). Where the replayed TCU sent the
    message tells where it is due (TCU_Status and a decimated TCU_Debug are not due at every
    step). Multicast loopback delivers a frame to each socket in turn, so the recorder may
    see a TCU frame on the other side of the plant's frames of a step:
    - late: the answer to the step before, recorded after the next PLANT_Speeds (the plant
      had its marker and went on; the answer to a step taken on PLANT_Time, which the plant
      does not wait for). Slot k-1 lacks it: there it goes. Left in slot k, it would push
      every later frame of its message one slot on, for the rest of the trace.
    - normal: due at slot k, not there yet: slot k.
    - early: the answer to the next step, recorded before that step's PLANT_Speeds (slot k
      holds the message already, or it is not due there): slot k+1."""
    if not rec.has(by_id, k - 1, msg) and rep.has(by_id, k - 1, msg):
        return k - 1
    if rep.has(by_id, k, msg) and not rec.has(by_id, k, msg):
        return k
    return k + 1


def _received(node: TcuNode) -> dict:
    """How the replayed TCU judged the recorded frames: per message received / rejected, and
    with SecOC its verifiers' counts (with another key than the run's, every MAC fails)."""
    rep = node.io.report()
    return {"messages": rep["messages"], **({"secoc": rep["secoc"]} if "secoc" in rep else {})}


def _diag_report(node: TcuNode, frames, diag_ids, replies) -> dict | None:
    if node.diag is None:
        return None
    resp_id = RESPONSE_ID
    rep = node.diag.report()
    return {"requests": rep["requests"], "calibration_writes": rep["calibration_writes"],
            "response_frames_recorded": sum(1 for m in frames if m.arbitration_id == resp_id),
            "response_frames_replayed": len(replies)}


def first_tick_index(frames, valve_id: int, by_id) -> int | None:
    """Index of the first tick's TCU_ValveCmd in a realtime trace (None: no tick): the last
    one before the first TCU_Debug or TCU_Status. The TCU sends its power-on command every
    period until the plant's first PLANT_Speeds; a tick's review frames follow its command,
    and frames from one sender reach the recorder in the order sent."""
    review = {i for i, m in by_id.items() if m.name in (DEBUG, STATUS)}
    last = None
    for i, m in enumerate(frames):
        if m.is_extended_id:
            continue
        if m.arbitration_id == valve_id:
            last = i
        elif m.arbitration_id in review:
            return last
    return None


def _replay_realtime(frames, node: TcuNode, own, by_id, diag_ids=frozenset(), replies=None) -> ReplayResult:
    valve_id = next(i for i, m in by_id.items() if m.name == VALVE_CMD)
    t0 = float(frames[0].timestamp or 0.0)
    n = sum(1 for m in frames if m.arbitration_id == valve_id and not m.is_extended_id)
    rec, rep = Steps.empty(max(n, 1)), Steps.empty(max(n, 1))
    times = np.full(max(n, 1), np.nan)
    first_tick = first_tick_index(frames, valve_id, by_id)
    slot = -1  # slot of the last recorded TCU_ValveCmd; the power-on commands come first
    started, t_first = False, None
    pending: list[can.Message] = []
    for i, msg in enumerate(frames):
        ts = float(msg.timestamp or 0.0) - t0
        if not msg.is_extended_id and msg.arbitration_id == valve_id:
            slot += 1
            times[slot] = ts
            rec.put(by_id, slot, msg)
            if first_tick is None or i < first_tick or not started:
                for f in node.power_on_frames():  # sent every period while waiting for the plant
                    rep.put(by_id, slot, f)
                continue
            # a tick of tcu.runner.TcuProcess.run_realtime: the frames since the last tick
            # (the process takes them as they arrive, between ticks; judged here at the
            # tick, less than a period later), then the step and its frames
            t_first = ts if t_first is None else t_first
            k = int(round((ts - t_first) / SAMPLE_S))
            for f in pending:
                node.receive(f, ts)
            pending.clear()
            node.compute(k, ts)
            for f in node.frames(k, ts):
                rep.put(by_id, slot, f)
            node.diag_work_after_step((replies if replies is not None else []).append)
            continue
        if not msg.is_extended_id and msg.arbitration_id in own:
            rec.put(by_id, slot, msg)  # TCU_Debug/TCU_Status follow their tick's command
            continue
        if not started:  # TcuProcess.wait_first_speeds (requests before it are dropped, as there)
            if msg.arbitration_id not in diag_ids:
                started = node.receive(msg, ts) == SPEEDS
        else:
            pending.append(msg)
    return ReplayResult("realtime", node.kind.label, node.cal.source, times, rec, rep, max(slot, 0))
