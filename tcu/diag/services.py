"""The UDS services the TCU answers, one class per service (as udsoncan's client has one per
service): each takes the request as data and returns the response payload or an NRC. They
act on the server (tcu.diag.server), which holds the session, the security state, the DTC
memory and the routine.

The checks follow ISO 14229-1's evaluation order (Figures 5 and 6): the server checks the
service and its session (0x11, 0x7F); for a service with a sub-function it then checks the
SID + sub-function length (0x13) and the sub-function, bit 7 stripped (0x12), before any
exact length; SecurityAccess's sequence check (0x24, a key without a seed) comes next; then
each service checks its exact length (0x13), request content (0x31), security (0x33) and
conditions (0x22).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from udsoncan import Response

from .dids import BY_ID, SNAPSHOT_DIDS
from .dtc_memory import AVAILABILITY_MASK
from .routine import ROUTINE_ID

C = Response.Code
DEFAULT, PROGRAMMING, EXTENDED = 0x01, 0x02, 0x03
ISO14229_1_FORMAT = 0x01  # DTCFormatIdentifier of 0x19 0x01


@dataclass(frozen=True)
class Request:
    sid: int
    data: bytes  # after the service ID
    functional: bool = False

    @property
    def sub(self) -> int | None:
        return self.data[0] & 0x7F if self.data else None

    @property
    def suppress(self) -> bool:
        return bool(self.data) and bool(self.data[0] & 0x80)


class Nrc(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


def _need(cond: bool, code: int) -> None:
    if not cond:
        raise Nrc(code)


class Service:
    sid: int
    sessions: frozenset[int] = frozenset((DEFAULT, EXTENDED))
    has_sub = False  # a sub-function parameter, with its suppress-positive-response bit
    # the sub-functions the server checks before the service (ISO 14229-1 Figure 6); None:
    # the service checks its own (RoutineControl: with its routine ID)
    subs: frozenset[int] | None = None

    def handle(self, srv, req: Request, now_s: float) -> bytes:
        raise NotImplementedError


class DiagnosticSessionControl(Service):
    sid, has_sub = 0x10, True
    sessions = frozenset((DEFAULT, PROGRAMMING, EXTENDED))
    subs = frozenset((DEFAULT, PROGRAMMING, EXTENDED))

    def handle(self, srv, req, now_s):
        _need(len(req.data) == 1, C.IncorrectMessageLengthOrInvalidFormat)
        if req.sub == PROGRAMMING:
            _need(srv.live.not_shifting and abs(srv.live.output_speed) < 0.5, C.ConditionsNotCorrect)
        srv.set_session(req.sub)
        return bytes((req.sub,)) + struct.pack(">HH", srv.p2_ms, srv.p2_star_ms // 10)


class TesterPresent(Service):
    sid, has_sub = 0x3E, True
    sessions = frozenset((DEFAULT, PROGRAMMING, EXTENDED))
    subs = frozenset((0x00,))

    def handle(self, srv, req, now_s):
        _need(len(req.data) == 1, C.IncorrectMessageLengthOrInvalidFormat)
        return b"\x00"


class ReadDataByIdentifier(Service):
    sid = 0x22
    sessions = frozenset((DEFAULT, PROGRAMMING, EXTENDED))

    def handle(self, srv, req, now_s):
        _need(len(req.data) >= 2 and len(req.data) % 2 == 0, C.IncorrectMessageLengthOrInvalidFormat)
        out = bytearray()
        for i in range(0, len(req.data), 2):
            did = int.from_bytes(req.data[i:i + 2], "big")
            d = BY_ID.get(did)
            if d is None or not srv.available(d) or (srv.session == PROGRAMMING and d.kind != "ident"):
                continue
            out += req.data[i:i + 2] + d.encode(srv.did_value(d))
        _need(bool(out), C.RequestOutOfRange)
        _need(len(out) < 4095, C.ResponseTooLong)
        return bytes(out)


class WriteDataByIdentifier(Service):
    sid = 0x2E
    sessions = frozenset((EXTENDED,))

    def handle(self, srv, req, now_s):
        _need(len(req.data) >= 3, C.IncorrectMessageLengthOrInvalidFormat)
        did = int.from_bytes(req.data[:2], "big")
        d = BY_ID.get(did)
        _need(d is not None and d.kind == "cal" and srv.available(d), C.RequestOutOfRange)
        _need(len(req.data) == 2 + d.size, C.IncorrectMessageLengthOrInvalidFormat)
        _need(srv.security.unlocked, C.SecurityAccessDenied)
        value = d.decode(req.data[2:])
        _need(d.in_range(value), C.RequestOutOfRange)
        # the calibration's own checks: its envelope, a table's increasing breakpoints, the
        # shift schedule's down line below the up line
        _need(srv.acceptable(d, value), C.RequestOutOfRange)
        srv.write_calibration(d, value, now_s)
        return req.data[:2]


class SecurityAccess(Service):
    sid, has_sub = 0x27, True
    sessions = frozenset((PROGRAMMING, EXTENDED))
    subs = frozenset((0x01, 0x02))

    def handle(self, srv, req, now_s):
        if req.sub == 0x02:  # Figure 6: the sequence check comes before the service's own checks
            _need(srv.security.seed is not None, C.RequestSequenceError)
        if req.sub == 0x01:
            _need(len(req.data) == 1, C.IncorrectMessageLengthOrInvalidFormat)
            seed, nrc = srv.security.request_seed(now_s)
            _need(nrc == 0, nrc)
            return b"\x01" + seed
        _need(len(req.data) == 5, C.IncorrectMessageLengthOrInvalidFormat)
        nrc = srv.security.send_key(bytes(req.data[1:]), now_s)
        _need(nrc == 0, nrc)
        return b"\x02"


class ReadDTCInformation(Service):
    sid, has_sub = 0x19, True
    subs = frozenset((0x01, 0x02, 0x04, 0x0A))

    def handle(self, srv, req, now_s):
        mem, sub = srv.memory, req.sub  # bit 7 is the suppress-positive-response bit, as for every sub-function
        if sub in (0x01, 0x02):
            _need(len(req.data) == 2, C.IncorrectMessageLengthOrInvalidFormat)
            hits = mem.matching(req.data[1])
            if sub == 0x01:
                return struct.pack(">BBBH", sub, AVAILABILITY_MASK, ISO14229_1_FORMAT, len(hits))
            return bytes((sub, AVAILABILITY_MASK)) + b"".join(n.to_bytes(3, "big") + bytes((st,)) for n, st in hits)
        if sub == 0x0A:
            _need(len(req.data) == 1, C.IncorrectMessageLengthOrInvalidFormat)
            return bytes((sub, AVAILABILITY_MASK)) + b"".join(
                n.to_bytes(3, "big") + bytes((st,)) for n, st in mem.status.items())
        if sub == 0x04:
            _need(len(req.data) == 5, C.IncorrectMessageLengthOrInvalidFormat)
            number, record = int.from_bytes(req.data[1:4], "big"), req.data[4]
            _need(number in mem.status and record in (0x01, 0xFF), C.RequestOutOfRange)
            out = bytearray(req.data[:4]) + bytes((mem.status[number],))
            snap = mem.snapshot.get(number)
            if snap is not None:
                out += bytes((0x01, len(SNAPSHOT_DIDS)))
                for d in SNAPSHOT_DIDS:
                    out += d.did.to_bytes(2, "big") + d.encode(snap.get(d.name, 0))
            return bytes(out)
        raise Nrc(C.SubFunctionNotSupported)  # not reached: the server checked ``subs``


class ClearDiagnosticInformation(Service):
    sid = 0x14

    def handle(self, srv, req, now_s):
        _need(len(req.data) == 3, C.IncorrectMessageLengthOrInvalidFormat)
        _need(srv.memory.clear(int.from_bytes(req.data, "big")), C.RequestOutOfRange)
        return b""


class ControlDTCSetting(Service):
    sid, has_sub = 0x85, True
    sessions = frozenset((EXTENDED,))
    subs = frozenset((0x01, 0x02))

    def handle(self, srv, req, now_s):
        srv.memory.setting_on = req.sub == 0x01
        return bytes((req.sub,))


class ECUReset(Service):
    sid, has_sub = 0x11, True
    sessions = frozenset((DEFAULT, PROGRAMMING, EXTENDED))
    subs = frozenset((0x01, 0x03))

    def handle(self, srv, req, now_s):
        _need(len(req.data) == 1, C.IncorrectMessageLengthOrInvalidFormat)
        _need(srv.live.not_shifting, C.ConditionsNotCorrect)  # never in the middle of a shift
        srv.reset_request = "hard" if req.sub == 0x01 else "soft"
        return bytes((req.sub,))


class RoutineControl(Service):
    sid, has_sub = 0x31, True
    sessions = frozenset((EXTENDED,))

    def handle(self, srv, req, now_s):
        _need(len(req.data) >= 3, C.IncorrectMessageLengthOrInvalidFormat)
        _need(req.sub in (0x01, 0x02, 0x03), C.SubFunctionNotSupported)
        _need(int.from_bytes(req.data[1:3], "big") == ROUTINE_ID, C.RequestOutOfRange)
        _need(len(req.data) == 3, C.IncorrectMessageLengthOrInvalidFormat)
        r = srv.routine
        head = bytes((req.sub,)) + req.data[1:3]  # the echo is bits 6-0 of the sub-function (ISO 14229-1)
        if req.sub == 0x01:
            _need(not r.running, C.RequestSequenceError)
            _need(r.conditions_ok(srv.live), C.ConditionsNotCorrect)
            r.start(now_s)
            srv.pending_routine = head
            return None  # the server answers 0x78 now and the result when the routine ends
        _need(r.status is not None, C.RequestSequenceError)
        if req.sub == 0x02:
            _need(r.running, C.RequestSequenceError)
            r.stop()
            srv.pending_routine = None
        return head + r.result()


SERVICES: dict[int, Service] = {s.sid: s for s in (
    DiagnosticSessionControl(), TesterPresent(), ReadDataByIdentifier(), WriteDataByIdentifier(),
    SecurityAccess(), ReadDTCInformation(), ClearDiagnosticInformation(), ControlDTCSetting(), ECUReset(),
    RoutineControl())}
