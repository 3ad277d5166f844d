"""The TCU's UDS server: requests in, responses out, time passed in. It holds the session
(S3 timeout back to default), SecurityAccess, the DTC memory, the routine and the
calibration values a tester wrote. The node (tcu.node) feeds it the reassembled ISO-TP
requests, calls ``tick`` once a step, applies written calibration values between shifts
(``take_calibration``) and performs a requested reset once the response is on its way.

``live`` is the node's view of its own state (tcu.diag.live.LiveData): live DIDs, the
freeze frame and the conditions of the routine, programming session and reset.
"""
from __future__ import annotations

import dataclasses
import random

from ..shift_schedule import SECTION as SCHEDULE, check as check_schedule
from .dids import BY_NAME, CAL_DIDS, IDENTIFICATION, Did, Identification
from .dtc_memory import DtcMemory
from .routine import NeutralIdleCheck
from .security import SecurityAccess
from .services import DEFAULT, EXTENDED, SERVICES, Nrc, Request

__all__ = ["DiagServer"]

RESPONSE_PENDING = 0x78
# NRCs a server does not send to a functionally addressed request (ISO 14229-1 7.5)
_SILENT_FUNCTIONAL = frozenset((0x11, 0x12, 0x31, 0x7E, 0x7F))


class DiagServer:
    def __init__(self, memory: DtcMemory, live, cal_values: dict[str, float], *, rng: random.Random | None = None,
                 ident: Identification = IDENTIFICATION, p2_ms: int = 50, p2_star_ms: int = 5000,
                 s3_s: float = 5.0, validate=None) -> None:
        self.memory, self.live, self.ident = memory, live, ident
        # validate(values) -> None or raises ValueError: the calibration's own checks of a
        # set of written values (the node's; a write it refuses is NRC 0x31)
        self.validate = validate
        self.p2_ms, self.p2_star_ms, self.s3_s = p2_ms, p2_star_ms, s3_s
        self.security = SecurityAccess(rng or random.Random())
        self.routine = NeutralIdleCheck()
        self.base_cal_values = dict(cal_values)
        self.cal_values = dict(cal_values)
        self.cal_pending = False
        self.cal_applied_at_s = 0.0
        self.writes: list[dict] = []  # every accepted write, for the node's report
        self.session = DEFAULT
        self.last_request_s = 0.0
        self.pending_routine: bytes | None = None
        self.reset_request: str | None = None
        self.requests = self.negative = 0

    # --- requests -----------------------------------------------------------------------
    def handle(self, payload: bytes, now_s: float, functional: bool = False) -> bytes | None:
        """The response to one request (None: no response, as suppressed or functional)."""
        if not payload:
            return None
        self.requests += 1
        self.last_request_s = now_s
        sid = payload[0]
        svc = SERVICES.get(sid)
        req = Request(sid, bytes(payload[1:]), functional)
        try:
            if svc is None:
                raise Nrc(0x11)
            if self.session not in svc.sessions:
                raise Nrc(0x7F)
            if svc.subs is not None:  # ISO 14229-1 Figure 6: before the service's own length checks
                if not req.data:
                    raise Nrc(0x13)
                if req.sub not in svc.subs:
                    raise Nrc(0x12)
            data = svc.handle(self, req, now_s)
        except Nrc as e:
            self.negative += 1
            if functional and e.code in _SILENT_FUNCTIONAL:
                return None
            return bytes((0x7F, sid, e.code))
        if data is None:
            return bytes((0x7F, sid, RESPONSE_PENDING))
        if svc.has_sub and req.suppress:
            return None
        return bytes((sid + 0x40,)) + data

    def tick(self, now_s: float) -> bytes | None:
        """Once a step: the S3 timeout, the routine; a response that is due now (the routine's)."""
        if self.session != DEFAULT and now_s - self.last_request_s > self.s3_s:
            self.set_session(DEFAULT)
        if self.routine.running and self.routine.step(now_s, self.live) and self.pending_routine:
            return self._routine_done()
        if self.pending_routine is not None and not self.routine.running:
            return self._routine_done()
        return None

    def _routine_done(self) -> bytes:
        head, self.pending_routine = self.pending_routine, None
        return b"\x71" + head + self.routine.result()

    # --- state changes (services and the node) ------------------------------------------
    def set_session(self, session: int) -> None:
        if session != self.session or session == DEFAULT:
            self.security.lock()
        if session != EXTENDED:
            self.routine.stop()  # its pending response goes out, status 'stopped', at the next tick
        if session == DEFAULT:
            self.memory.setting_on = True
        self.session = session

    def available(self, d: Did) -> bool:
        """A DID this TCU answers: every one but a table the calibration has another length of."""
        return d.kind != "cal" or d.name in self.cal_values

    def acceptable(self, d: Did, value) -> bool:
        """The calibration as it would be after this write passes the calibration's checks."""
        if self.validate is None:
            return True
        try:
            self.validate({**self.cal_values, d.name: value})
            return True
        except ValueError:
            return False

    def write_calibration(self, d: Did, value, now_s: float) -> None:
        self.cal_values[d.name] = value
        self.cal_pending = True
        # stamped in SimTime (the plant's, as the trace and the fault specs), not the node's clock
        self.writes.append({"did": f"0x{d.did:04X}", "name": d.name, "key": d.cal_key, "value": value,
                            "written_s": self._sim_time(), "applied_s": None})

    def take_calibration(self, now_s: float) -> dict | None:
        """The written values, once, when they are to be applied (the node calls this between
        shifts only); their keys are DID names."""
        if not self.cal_pending:
            return None
        self.cal_pending = False
        self.cal_applied_at_s = self._sim_time()
        for w in self.writes:
            if w["applied_s"] is None:
                w["applied_s"] = self.cal_applied_at_s
        return dict(self.cal_values)

    def _sim_time(self) -> float:
        return round(float(self.live.value("sim_time")), 6)

    def reset(self, hard: bool) -> None:
        """After ECUReset: soft restarts the application's diagnostics (default session, locked,
        routine stopped); hard also drops the written calibration (it lived in RAM)."""
        self.reset_request = None
        self.routine.stop()
        self.pending_routine = None
        self.set_session(DEFAULT)
        if hard:
            self.cal_values = dict(self.base_cal_values)
            self.cal_pending = False

    # --- values -------------------------------------------------------------------------
    def did_value(self, d: Did):
        if d.kind == "ident":
            return self.session if d.name == "active_session" else self.ident.value(d.name)
        if d.kind == "cal":
            return self.cal_values[d.name]  # (the services ask only for DIDs it has: available())
        if d.name == "calibration_pending":
            return int(self.cal_pending)
        if d.name == "calibration_applied_at":
            return self.cal_applied_at_s
        return self.live.value(d.name)


def cal_values_of(cal, schedule) -> dict:
    """The calibration DIDs' values in a calibration (tcu.calibration.Calibration) and a shift
    schedule (tcu.shift_schedule.ShiftSchedule): floats, tables as tuples. A table whose
    length is not the DID's (a calibration file with a longer map) is left out: that DID is
    then not available (a read skips it, a write answers 0x31)."""
    out = {}
    for d in CAL_DIDS:
        sec, key = d.cal_key.split(".")
        v = getattr(schedule if sec == SCHEDULE else getattr(cal, sec), key)
        if isinstance(v, tuple):
            if len(v) == d.count:
                out[d.name] = tuple(float(x) for x in v)
        else:
            out[d.name] = float(v)
    return out


def apply_cal_values(cal, schedule, values: dict):
    """(calibration, schedule) with the calibration DIDs' values put in (new frozen objects),
    checked as a file would be: the calibration's envelope and tables, the schedule's ranges
    and its down line against the up line. Raises ValueError (CalibrationError) naming the key."""
    sections: dict[str, dict] = {}
    for name, v in values.items():
        sec, key = BY_NAME[name].cal_key.split(".")
        # a table as a file gives it (Calibration.replace takes arrays as lists)
        sections.setdefault(sec, {})[key] = list(v) if isinstance(v, tuple) and sec != SCHEDULE else v
    sched_values = sections.pop(SCHEDULE, {})
    cal = cal.replace(**sections) if sections else cal
    if sched_values:
        schedule = dataclasses.replace(schedule, **sched_values)
    check_schedule(schedule, "written over UDS", cal)
    return cal, schedule
