"""The fault-injecting bus: a python-can bus that wraps a node's own bus and applies the
wire faults (drop, corrupt-crc, delay, freeze-counter, stop, nan, dlc, withhold, resync; grammar
and expected reactions in hil_scripts.faults.grammar) to the frames *that node sends*, i.e. to
what goes on the wire, so the recorder and every receiver see the faulty frame (or its absence).

``withhold`` and ``resync`` are an attacker on the wire (one that wins arbitration, or a
gateway): the genuine frame is kept off the bus and sent again later, when its freshness value
is old; ``resync`` first sends earlier frames again (rejections in a row make the receiver
resynchronise) and, on PLANT_Speeds, a PLANT_Truth whose SimTime (the TCU's unauthenticated
resynchronisation hint) names the withheld frame's step.

It is handed in by the launcher (hil_scripts.nodes.with_faults), never imported by a product.
Time is SimTime: the plant's wrapper reads it from the PLANT_Time frames it sends, the
TCU's from the PLANT_Time frames it receives. Seeded and driven by SimTime, inside the
sender's step, so a lockstep fault run is reproducible bit for bit.
"""
from __future__ import annotations

import random
from collections import deque

import can

from dbc import load_database
from dbc.messages import SAMPLE_S, SPEEDS, carrier, simtime_goes_on
from dbc.profiles import get_profile
from dbc.e2e import data_id_of, profile2_crc
from dbc.node.shell import WrappingBus
from dbc.secoc import RESYNC_AFTER

from hil_scripts.faults.grammar import HOLDING_KINDS, FaultSpec, parse_fault

__all__ = ["FaultBus", "fault_wrapper"]


def fault_rng(seed: int, index: int, spec: FaultSpec) -> random.Random:
    return random.Random(f"{seed}:{index}:{spec.text}")


class _WireFault:
    def __init__(self, spec: FaultSpec, rng: random.Random, db=None) -> None:
        self.spec, self.rng = spec, rng
        db = db if db is not None else load_database()
        self.msg = db.get_message_by_name(spec.message)
        self.data_id = data_id_of(self.msg)
        self.done = False          # one-shot faults
        self.frozen: int | None = None
        self.held: deque = deque()  # delay: (due_s, frame)
        self.passed = True  # the frame of the last apply() went out (as it was or altered)
        self.injected = 0
        self.first_s: float | None = None
        self.released: list[can.Message] = []  # frames held earlier and sent by the last apply()
        self.recent: deque = deque(maxlen=RESYNC_AFTER)  # resync: frames that went out on time
        self.sent_again = 0  # withhold/resync: held frames put on the wire late (and resync's extras)
        self.time_frame: can.Message | None = None  # resync: the sender's last SimTime frame
        self._time_msg = db.get_message_by_name(carrier("SimTime", db))
        # resync on PLANT_Speeds: the TCU resynchronises around SimTime (tcu.tcu_frames)
        self.hints = spec.kind == "resync" and self.msg.name == SPEEDS

    def _mark(self, t: float) -> None:
        self.injected += 1
        if self.first_s is None:
            self.first_s = t

    def _crc(self, data: bytearray) -> None:
        if self.data_id is not None:
            data[0] = profile2_crc(data, self.data_id)

    def apply(self, frame: can.Message, t: float) -> list[can.Message]:
        """Frames to send in place of `frame` (possibly none, possibly released held ones);
        ``passed``: whether `frame` itself (or its altered version) is among them."""
        s = self.spec
        self.released = []
        self.passed = s.kind not in ("delay", "drop", "stop", *HOLDING_KINDS) or not s.active(t) or self.done
        if s.kind in HOLDING_KINDS:
            return self._hold(frame, t)
        if s.kind == "delay":
            out = []
            if not s.active(t):
                out = [f for _, f in self.held]  # window over: the queue drains at once, in order
                self.released = list(out)
                self.held.clear()
                return out + [frame]
            while self.held and self.held[0][0] <= t + 1e-9:
                out.append(self.held.popleft()[1])
            self.released = list(out)
            self.held.append((t + s.delay_s, frame))
            self._mark(t)
            return out
        if self.done or not s.active(t):
            return [frame]
        data = bytearray(frame.data)
        if s.kind == "drop":
            if self.rng.random() < s.probability:
                self._mark(t)
                return []
            self.passed = True
            return [frame]
        if s.kind == "stop":
            self._mark(t)
            return []
        if s.kind == "corrupt-crc":
            if self.rng.random() < s.probability:
                data[0] ^= 0xFF
                self._mark(t)
            else:
                return [frame]
        elif s.kind == "freeze-counter":
            if self.frozen is None:
                self.frozen = data[1] & 0x0F
            data[1] = (data[1] & 0xF0) | self.frozen
            self._crc(data)
            self._mark(t)
        elif s.kind == "nan":
            raw = self.msg.decode(bytes(data), scaling=False, decode_choices=False)
            sig = self.msg.get_signal_by_name(s.signal)
            raw[s.signal] = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
            data = bytearray(self.msg.encode(raw, scaling=False, strict=False, padding=False))
            self._crc(data)  # the counter stays the sender's: a validly protected frame
            self._mark(t)
            self.done = s.one_shot
        elif s.kind == "dlc":
            data = (data + bytearray(8))[:s.dlc]
            self._mark(t)
            self.done = s.one_shot
        # (fd-secoc: a secured frame so altered fails its MAC at the receiver, as on a real bus)
        return [_copy(frame, bytes(data))]

    def _hold(self, frame: can.Message, t: float) -> list[can.Message]:
        """withhold / resync: hold the frames of the window, each sent LAG after it was due;
        held frames go out before the frame in hand, which passes after the window."""
        s, out = self.spec, []
        while self.held and self.held[0][0] <= t + 1e-9:
            held_at, f = self.held.popleft()[1]
            extra = []
            if s.kind == "resync":
                extra = [_copy(m, bytes(m.data)) for m in self.recent]  # replays: rejections in a row
                if self.hints and self.time_frame is not None:
                    extra.append(self._hint(held_at))
            self.released += extra + [f]
            self.sent_again += len(extra) + 1
            out += extra + [f]
        if not self.done and s.active(t):
            self.held.append((t + s.delay_s, (t, frame)))
            self._mark(t)
            self.done = s.one_shot
        else:
            self.recent.append(frame)
            out.append(frame)
        return out

    def _hint(self, held_at: float) -> can.Message:
        """The last SimTime frame with SimTime set to the step of the frame held at `held_at`
        (not authenticated: a receiver takes it as its resynchronisation hint)."""
        m, f = self._time_msg, self.time_frame
        sig = m.decode(bytes(f.data), decode_choices=False)
        sig["SimTime"] = round(held_at / SAMPLE_S) * SAMPLE_S
        return _copy(f, m.encode(sig, strict=False, padding=False))


def _copy(frame: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, data=data, dlc=len(data),
                       is_extended_id=frame.is_extended_id, is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch)


class FaultBus(WrappingBus):
    """Wraps a node's bus; applies the wire faults of `node` ("PLANT"/"TCU") to sent frames."""

    def __init__(self, bus: can.BusABC, specs: list[FaultSpec], node: str, seed: int = 0, db=None) -> None:
        super().__init__(bus)
        self.node = node
        self.db = db = db if db is not None else load_database()  # the run's bus profile's
        self._time_msg = db.get_message_by_name(carrier("SimTime", db))
        self._time_period_s = (self._time_msg.cycle_time or 1) / 1000.0
        self.sim_s: float | None = None
        self.faults: dict[int, list[_WireFault]] = {}
        for i, s in enumerate(specs):
            if s.sender == node:
                self.faults.setdefault(s.frame_id, []).append(_WireFault(s, fault_rng(seed, i, s), db))
        self.wire: dict[int, int] = {}  # every frame put on the wire, per ID
        self._went_out: dict[int, bool] = {}

    def _clock(self, frame: can.Message) -> None:
        if frame.arbitration_id == self._time_msg.frame_id and not frame.is_extended_id \
                and len(frame.data) == self._time_msg.length:
            try:
                st = float(self._time_msg.decode(bytes(frame.data))["SimTime"])
            except Exception:  # a bad frame on the bus must not stop the node
                return
            if simtime_goes_on(st, self.sim_s, self._time_period_s):  # not a spoofed earlier time
                self.sim_s = st

    def last_frame_on_wire(self, arbitration_id: int) -> bool:
        """Whether the frame with this ID last handed to send() went on the wire (as it was or
        altered), not held back or dropped (dbc.node.shell.last_frame_on_wire)."""
        return self._went_out.get(arbitration_id, True)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.node == "PLANT":
            self._clock(msg)
        faults = self.faults.get(msg.arbitration_id, ())
        if msg.arbitration_id == self._time_msg.frame_id:
            for fs in self.faults.values():
                for f in fs:
                    if f.hints:
                        f.time_frame = msg  # resync's hint is a copy of it
        out, went = [msg], True
        for f in faults:
            nxt = []
            for i, m in enumerate(out):
                nxt += f.apply(m, self.sim_s) if self.sim_s is not None else [m]
                if went and i == len(out) - 1 and self.sim_s is not None:
                    went = f.passed  # msg's own frame is the last one of out while it goes on
            out = nxt
        self._went_out[msg.arbitration_id] = went
        for m in out:
            self.wrapped.send(m, timeout)
            self.wire[m.arbitration_id] = self.wire.get(m.arbitration_id, 0) + 1

    def _recv_internal(self, timeout: float | None):
        frame = self.wrapped.recv(timeout)
        if frame is not None and self.node == "TCU":
            self._clock(frame)
        return frame, True

    def injection_report(self) -> dict:
        names = {m.frame_id: m.name for m in self.db.messages}
        return {"faults": [{"fault": f.spec.text, "injected": f.injected, "first_injected_s": f.first_s,
                            **({"sent_late": f.sent_again} if f.spec.kind in HOLDING_KINDS else {})}
                           for fs in self.faults.values() for f in fs],
                "on_wire": {names.get(i, f"0x{i:03X}"): n for i, n in sorted(self.wire.items())}}


def fault_wrapper(fault_texts: list[str], seed: int = 0, profile=None):
    """A ``wrap_bus`` for dbc.node.shell.run_node: the node's bus in a FaultBus when any of
    the faults is sent by that node, else the bus itself."""
    def wrap(bus: can.BusABC, node: str, mode: str) -> can.BusABC:
        specs = [parse_fault(t, mode) for t in fault_texts]
        if not any(s.sender == node for s in specs):
            return bus
        return FaultBus(bus, specs, node, seed, get_profile(profile).database())
    return wrap
