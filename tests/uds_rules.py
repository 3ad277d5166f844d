"""The service rules of the UDS oracle (tests/uds_oracle.py): for one request in one possible
state of the server, every outcome a conforming server may give, each with what a positive
response must hold and the state it leaves.

Each service is written as its checks in evaluation order: ``fail`` is an ordered check (the
first that fails settles the request), ``group`` a set of checks whose mutual order the oracle
does not pin (any failing one's NRC is acceptable). A condition is True (fails), False, or None
(may fail: a world fact too close to its threshold), and None keeps both branches. The
services, DIDs, DTCs, routine and key are those of docs/diagnostics.md (tests/uds_spec.py);
the order before the service's own checks is ISO 14229-1 Figures 5 and 6.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace
from typing import Callable, Iterable

from . import uds_spec as U

TIMER_TOL_S = 0.050  # a timer (lockout, S3) this close to its end may have run out or not


@dataclass(frozen=True)
class World:
    """The conditions the document names, from the plant (True / False; None: too close to tell)."""
    standstill: bool | None = False
    routine_speed_ok: bool | None = True
    shifting: bool = False


@dataclass(frozen=True)
class State:
    session: int = U.DEFAULT
    unlocked: bool = False
    seed: bytes | str | None = None  # the outstanding seed; "?" issued but not seen (suppressed)
    attempts: int = 0
    lockout_until_s: float = -math.inf
    routine: int | None = None  # None: never run; RUNNING; a final status; -1: ended, status not seen
    cal: tuple = (None,) * len(U.CAL_DIDS)  # RAM value (its raw bytes) of each cal DID, None: not seen
    file_cal: tuple = (None,) * len(U.CAL_DIDS)  # the calibration file's value, once read
    dirty: frozenset = frozenset()  # cal DIDs written since the last hard reset (RAM is not the file)
    last_request_s: float = 0.0
    last_response_s: float = 0.0


@dataclass(frozen=True)
class Outcome:
    nrc: int | None  # None: the positive response
    nexts: Callable[[bytes | None], Iterable[State]]
    check: Callable[[bytes], str | None] | None = None
    suppress: bool = False  # positive, suppress bit set

    def describe(self, functional: bool) -> str:
        if self.nrc is None:
            return "positive" + (" (suppressed: no response)" if self.suppress else "")
        silent = functional and self.nrc in U.SILENT_FUNCTIONAL
        name = f"NRC 0x{self.nrc:02X} {U.NRC_NAMES.get(self.nrc, '')}"
        return name + (" (functional: no response)" if silent else "")


def _not(x):
    return None if x is None else not x


class _Eval:
    """Builds the outcomes of one request in one state, check after check."""

    def __init__(self, s: State, req: bytes, functional: bool, now_s: float, world: World):
        self.s, self.req, self.functional, self.now, self.world = s, req, functional, now_s, world
        self.outs: list[Outcome] = []
        self.suppress = False

    def fail(self, nrc: int, cond) -> bool:
        """An ordered check: cond True (fails), False (passes), None (may fail). True: stop here."""
        return self.group((nrc, cond))

    def group(self, *checks) -> bool:
        """Checks whose mutual order is not pinned: any failing one's NRC is acceptable."""
        definite = False
        for nrc, cond in checks:
            if cond is None or cond:
                self.negative(nrc)
                definite |= cond is True
        return definite

    def negative(self, nrc: int, nxt: State | None = None) -> None:
        s = nxt or self.s
        self.outs.append(Outcome(nrc, lambda p, s=s: (s,)))

    def positive(self, check, nexts=None) -> None:
        self.outs.append(Outcome(None, nexts or (lambda p, s=self.s: (s,)), check, self.suppress))


def _exact(expected: bytes) -> Callable[[bytes], str | None]:
    return lambda p: None if p == expected else f"expected {expected.hex(' ')}"


# --- the services --------------------------------------------------------------------------
def _session_control(e: _Eval, sub: int) -> None:
    if e.fail(0x13, len(e.req) != 2):
        return
    if sub == U.PROGRAMMING and e.fail(0x22, e.world.shifting or _not(e.world.standstill)):
        return
    e.positive(_exact(bytes((0x50, sub)) + struct.pack(">HH", U.P2_MS, U.P2_STAR_MS // 10)),
               lambda p: enter_session(e.s, sub))


def enter_session(s: State, new: int) -> list[State]:
    if new == s.session and new != U.DEFAULT:
        # re-entering the active non-default session: the document only says that *leaving* a
        # session locks; whether a re-entry re-locks is left to the server
        return [s, replace(s, unlocked=False, seed=None)]
    routine = U.STOPPED if (new != U.EXTENDED and s.routine == U.RUNNING) else s.routine
    return [replace(s, session=new, unlocked=False, seed=None, routine=routine)]


def _tester_present(e: _Eval, sub: int) -> None:
    if e.fail(0x13, len(e.req) != 2):
        return
    e.positive(_exact(b"\x7E\x00"))


def _read_data(e: _Eval) -> None:
    r, s = e.req, e.s
    if e.fail(0x13, len(r) < 3 or (len(r) - 1) % 2 != 0):
        return
    dids = [int.from_bytes(r[i:i + 2], "big") for i in range(1, len(r), 2)]
    # unsupported DIDs are left out (ISO 14229-1:2013 10.2, 2020 11.2: at least one supported
    # gives a positive response); duplicates are answered as often as asked
    ok = [d for d in dids if d in U.DIDS and (s.session != U.PROGRAMMING or U.DIDS[d].kind == "ident")]
    if e.fail(0x31, not ok):
        return
    if e.fail(0x14, 1 + sum(2 + U.DIDS[d].size for d in ok) > U.MAX_PAYLOAD):
        return
    e.positive(lambda p: _check_read(s, ok, p), lambda p: (_learn(s, ok, p),))


def _records(ok: list[int], p: bytes) -> list[tuple[int, bytes]]:
    out, i = [], 1
    for d in ok:
        out.append((int.from_bytes(p[i:i + 2], "big"), p[i + 2:i + 2 + U.DIDS[d].size]))
        i += 2 + U.DIDS[d].size
    return out


def _check_read(s: State, ok: list[int], p: bytes) -> str | None:
    if len(p) != 1 + sum(2 + U.DIDS[d].size for d in ok):
        return f"expected the records of DIDs {', '.join(f'0x{d:04X}' for d in ok)} in that order"
    for want, (did, data) in zip(ok, _records(ok, p)):
        spec = U.DIDS[want]
        if did != want:
            return f"record for DID 0x{did:04X} where 0x{want:04X} was asked"
        if spec.kind == "ident" and spec.size > 1 and not all(0x20 <= c < 0x7F for c in data):
            return f"{spec.name} is not printable ASCII: {data!r}"
        if spec.values is not None and data[0] >= spec.values:
            return f"{spec.name} = {data[0]}: not one of its {spec.values} documented values"
        if did == 0xF186 and data[0] != s.session:
            return f"active_session reads {data[0]} in session {s.session}"
        if spec.kind == "cal":
            known = s.cal[U.CAL_DIDS.index(did)]
            if known is not None and data != known:
                return f"{spec.name} reads {data.hex()} where {known.hex()} is in RAM (last written or read)"
            vals = _floats(data, spec)
            if any(_outside(v, spec) is True for v in vals):
                return f"{spec.name} = {vals!r}: outside its write range"
    return None


def _learn(s: State, ok: list[int], p: bytes) -> State:
    cal, file_cal = list(s.cal), list(s.file_cal)
    for did, data in _records(ok, p):
        if did in U.CAL_DIDS:
            i = U.CAL_DIDS.index(did)
            cal[i] = data
            if did not in s.dirty:
                file_cal[i] = data
    return replace(s, cal=tuple(cal), file_cal=tuple(file_cal))


def _floats(data: bytes, spec: U.DidSpec) -> tuple[float, ...]:
    return struct.unpack(f">{spec.count}f", data[:4 * spec.count])


def _any(conds) -> bool | None:
    """True if any is True, else None if any is None, else False."""
    conds = list(conds)
    return True if any(c is True for c in conds) else None if any(c is None for c in conds) else False


HYSTERESIS_TOL_KMH = 1e-3  # float32 values: a margin this small may fall either side


def _down_line_too_high(s: State, did: int, vals: tuple) -> bool | None:
    """Whether the write leaves the down line less than hysteresis_min_kmh below the up line
    (None: a value it needs was never seen, or too close to tell)."""
    names = (*U.UP_LINE, *U.DOWN_LINE, U.HYSTERESIS)
    if did not in names:
        return False
    known = {}
    for d in names:
        raw = s.cal[U.CAL_DIDS.index(d)]
        if d == did:
            known[d] = vals
        elif raw is None:
            return None
        else:
            known[d] = _floats(raw, U.DIDS[d])
    (ux, uy), (dx, dy), (h,) = (known[d] for d in U.UP_LINE), (known[d] for d in U.DOWN_LINE), known[U.HYSTERESIS]
    if any(b <= a for xs in (ux, dx) for a, b in zip(xs, xs[1:])):
        return None  # the other axis is not a table (cannot be: it was accepted or read)

    def at(xs, ys, x):  # linear, held beyond the ends
        if x <= xs[0]:
            return ys[0]
        for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
            if x <= x1:
                return y0 + (y1 - y0) * (x - x0) / (x1 - x0)
        return ys[-1]
    margins = [at(ux, uy, x) - h - at(dx, dy, x) for x in sorted(set(ux) | set(dx))]
    return _any(True if m < -HYSTERESIS_TOL_KMH else None if m < HYSTERESIS_TOL_KMH else False for m in margins)


def _outside(v: float, spec: U.DidSpec):
    """True outside the write range, False inside, None within print rounding of a bound."""
    if not math.isfinite(v):
        return True
    tol_lo, tol_hi = (abs(b) * U.RANGE_PRINT_RTOL for b in (spec.lo, spec.hi))
    if spec.lo + tol_lo <= v <= spec.hi - tol_hi:
        return False
    if v < spec.lo - tol_lo or v > spec.hi + tol_hi:
        return True
    return None


def _write_data(e: _Eval) -> None:
    r, s = e.req, e.s
    if e.fail(0x13, len(r) < 4):  # SID, DID, at least one data byte
        return
    did = int.from_bytes(r[1:3], "big")
    spec = U.DIDS.get(did)
    if e.fail(0x31, spec is None or spec.kind != "cal"):
        return
    if e.group((0x33, not s.unlocked), (0x13, len(r) != 3 + spec.size)):
        return
    vals = _floats(r[3:], spec)
    if e.fail(0x31, _any(_outside(v, spec) for v in vals)):
        return
    if e.fail(0x31, did in U.AXES and any(b <= a for a, b in zip(vals, vals[1:]))):
        return
    if e.fail(0x31, _down_line_too_high(s, did, vals)):
        return
    i = U.CAL_DIDS.index(did)
    e.positive(_exact(b"\x6E" + r[1:3]), lambda p: (replace(
        s, cal=s.cal[:i] + (bytes(r[3:3 + spec.size]),) + s.cal[i + 1:], dirty=s.dirty | {did}),))


def _security(e: _Eval, sub: int) -> None:
    r, s = e.req, e.s
    if sub == 0x02 and e.fail(0x24, s.seed is None):  # Figure 6: the sequence check, before the length
        return
    if sub == 0x01:
        locked_out = _band(e.now, s.lockout_until_s)
        if e.group((0x13, len(r) != 2), (0x37, locked_out)):
            return
        if s.unlocked:  # ISO 14229-1:2013 9.4: an unlocked server answers the seed 0
            e.positive(_exact(b"\x67\x01\x00\x00\x00\x00"))
        else:
            e.positive(_check_seed, lambda p: (replace(s, seed=bytes(p[2:6]) if p else "?"),))
        return
    if e.fail(0x13, len(r) != 6):
        return
    if isinstance(s.seed, bytes) and bytes(r[2:6]) == U.key_for(s.seed):
        e.positive(_exact(b"\x67\x02"), lambda p: (replace(s, unlocked=True, seed=None, attempts=0),))
    elif s.attempts + 1 >= U.MAX_ATTEMPTS:
        e.negative(0x36, replace(s, seed=None, attempts=0, lockout_until_s=e.now + U.LOCKOUT_S))
    else:
        e.negative(0x35, replace(s, seed=None, attempts=s.attempts + 1))


def _band(now: float, until: float):
    """now < until: True, False, or None within the timing tolerance."""
    if now < until - TIMER_TOL_S:
        return True
    return False if now > until + TIMER_TOL_S else None


def _check_seed(p: bytes) -> str | None:
    if len(p) != 6 or p[:2] != b"\x67\x01":
        return "expected 67 01 and a 4-byte seed"
    return "a locked server's seed is not 0" if p[2:] == b"\0\0\0\0" else None


def _read_dtc(e: _Eval, sub: int) -> None:
    r = e.req
    if e.fail(0x13, len(r) != {0x01: 3, 0x02: 3, 0x04: 6, 0x0A: 2}[sub]):
        return
    if sub == 0x04:
        dtc = int.from_bytes(r[2:5], "big")
        if e.fail(0x31, dtc not in U.DTCS or r[5] not in U.SNAPSHOT_RECORDS):
            return
    e.positive(lambda p: _check_dtc(sub, r, p))


def _dtc_status_error(st: int) -> str | None:
    """ISO 14229-1 annex D: bits the document does not support, and implications between bits."""
    tf, tftoc, pdtc, cdtc, tncslc, tfslc, tnctoc = (bool(st & (1 << b)) for b in (0, 1, 2, 3, 4, 5, 6))
    if st & ~U.AVAILABILITY_MASK:
        return f"status 0x{st:02X} has bits outside the availability mask"
    if (tf or pdtc or cdtc) and not tfslc:
        return f"status 0x{st:02X}: failed, pending or confirmed without testFailedSinceLastClear"
    if (tftoc and tnctoc) or (tfslc and tncslc):
        return f"status 0x{st:02X}: failed and not completed in the same period"
    return None


def _check_dtc(sub: int, r: bytes, p: bytes) -> str | None:
    if p[:2] != bytes((0x59, sub)):
        return f"expected 59 {sub:02X}"
    if sub == 0x01:
        if len(p) != 6 or p[2] != U.AVAILABILITY_MASK or p[3] not in U.DTC_FORMATS:
            return "expected 59 01 7F, a DTC format identifier and a 2-byte count"
        return None if int.from_bytes(p[4:6], "big") <= len(U.DTCS) else "more DTCs counted than exist"
    if sub == 0x04:
        if p[2:5] != r[2:5] or len(p) < 6:
            return "expected the DTC echoed and its status"
        if (err := _dtc_status_error(p[5])) is not None:
            return err
        if len(p) == 6:
            return None  # no freeze frame stored
        if p[6] != 0x01 or len(p) < 8:
            return "the only snapshot record is number 1"
        dids, i = [], 8
        while i + 2 <= len(p) and int.from_bytes(p[i:i + 2], "big") in U.DIDS:
            d = int.from_bytes(p[i:i + 2], "big")
            dids.append(d)
            i += 2 + U.DIDS[d].size
        if i != len(p) or set(dids) != U.SNAPSHOT_DIDS or p[7] != len(dids):
            return "the freeze frame is not the documented DIDs, each once, counted"
        return None
    if p[2] != U.AVAILABILITY_MASK or (len(p) - 3) % 4:
        return "expected 59 xx 7F and 4-byte DTC records"
    recs = [(int.from_bytes(p[i:i + 3], "big"), p[i + 3]) for i in range(3, len(p), 4)]
    numbers = [n for n, _ in recs]
    if len(set(numbers)) != len(numbers) or not set(numbers) <= set(U.DTCS):
        return f"unknown or repeated DTCs {', '.join(f'{n:06X}' for n in numbers)}"
    if sub == 0x0A and set(numbers) != set(U.DTCS):
        return "0x0A lists every supported DTC"
    for n, st in recs:
        if sub == 0x02 and not st & r[2]:
            return f"DTC {n:06X} status 0x{st:02X} does not match the mask 0x{r[2]:02X}"
        if (err := _dtc_status_error(st)) is not None:
            return f"DTC {n:06X}: {err}"
    return None


def _clear_dtc(e: _Eval) -> None:
    r = e.req
    if e.fail(0x13, len(r) < 4):
        return
    if len(r) == 5 and e.group((0x13, True), (0x31, True)):  # 2020: MemorySelection, not supported
        return
    if e.fail(0x13, len(r) != 4):
        return
    group = int.from_bytes(r[1:4], "big")
    if e.fail(0x31, group != U.GROUP_ALL_DTCS and group not in U.DTCS):
        return
    e.positive(_exact(b"\x54"))


def _control_dtc_setting(e: _Eval, sub: int) -> None:
    if len(e.req) > 2:  # a DTCSettingControlOptionRecord: a server may take it or refuse it
        e.group((0x13, None), (0x31, None))
    e.positive(_exact(bytes((0xC5, sub))))


def _ecu_reset(e: _Eval, sub: int) -> None:
    if e.fail(0x13, len(e.req) != 2):
        return
    if e.fail(0x22, e.world.shifting):
        return
    e.positive(_exact(bytes((0x51, sub))), lambda p: _reset(e.s, sub == U.HARD_RESET))


def _reset(s: State, hard: bool) -> list[State]:
    """The document: default session, locked, routine stopped; hard: the RAM calibration is the
    file's again. It does not say whether the attempt counter, the lockout or (hard) the last
    routine result survive: each is allowed either way."""
    routine = U.STOPPED if s.routine == U.RUNNING else s.routine
    base = replace(s, session=U.DEFAULT, unlocked=False, seed=None, routine=routine)
    if hard:
        base = replace(base, cal=s.file_cal, dirty=frozenset())
    out = {base, replace(base, attempts=0, lockout_until_s=-math.inf)}
    if hard:
        out |= {replace(x, routine=None) for x in out}
    return list(out)


def _routine(e: _Eval) -> None:
    r, s = e.req, e.s
    if e.fail(0x13, len(r) < 2):
        return
    sub = r[1] & 0x7F
    rid = int.from_bytes(r[2:4], "big") if len(r) >= 4 else None
    if e.group((0x13, len(r) < 4), (0x12, sub not in U.SERVICES[0x31].subs),
               (0x31, rid is not None and rid != U.ROUTINE_ID)):
        return
    if e.fail(0x13, len(r) != 4):
        return
    head = bytes((0x71, sub)) + r[2:4]
    if sub == 0x01:
        if e.group((0x24, s.routine == U.RUNNING), (0x22, e.world.shifting or _not(e.world.routine_speed_ok))):
            return
        e.positive(lambda p: _check_result(head, p, (U.PASSED, U.FAILED, U.ABORTED)),
                   lambda p: (replace(s, routine=p[4] if p else -1),))
    elif sub == 0x02:
        if e.fail(0x24, s.routine != U.RUNNING):
            return
        e.positive(lambda p: _check_result(head, p, (U.STOPPED,)), lambda p: (replace(s, routine=U.STOPPED),))
    else:
        if e.fail(0x24, s.routine is None):
            return
        allowed = tuple(range(5)) if s.routine == -1 else (s.routine,)
        e.positive(lambda p: _check_result(head, p, allowed))


def _check_result(head: bytes, p: bytes, statuses) -> str | None:
    if p[:4] != head or len(p) != 4 + struct.calcsize(U.ROUTINE_RECORD_FMT):
        return f"expected {head.hex(' ')} and the 7-byte result record"
    status, turbine, engine, t_ms = struct.unpack(U.ROUTINE_RECORD_FMT, p[4:])
    if status not in statuses:
        return f"routine status {status}, expected one of {statuses}"
    if status == U.PASSED:
        if not (engine >= 10 * U.ROUTINE_ENGINE_MIN_RAD_S - 1 and turbine >= U.ROUTINE_PASS_RATIO * engine - 1
                and t_ms <= 1000 * U.ROUTINE_MAX_S + 1):
            return f"'passed' with turbine {turbine / 10} rad/s, engine {engine / 10} rad/s after {t_ms} ms"
    elif t_ms != U.NO_TIME and status != U.RUNNING:
        return f"status {status} with a time to pass {t_ms} ms"
    return None


# services whose sub-function Figure 6 checks before the service's own checks
_FIGURE_6 = {0x10: _session_control, 0x3E: _tester_present, 0x27: _security, 0x19: _read_dtc,
             0x85: _control_dtc_setting, 0x11: _ecu_reset}
# services without a sub-function, and RoutineControl, which judges its own with the routine ID
_OWN_CHECKS = {0x22: _read_data, 0x2E: _write_data, 0x14: _clear_dtc, 0x31: _routine}


def outcomes(s: State, req: bytes, functional: bool, now_s: float, world: World) -> list[Outcome]:
    """Every conforming outcome of the request in state s."""
    e = _Eval(s, req, functional, now_s, world)
    spec = U.SERVICES.get(req[0])
    if e.fail(0x11, spec is None) or e.fail(0x7F, s.session not in spec.sessions):
        return e.outs
    if req[0] in _FIGURE_6:
        if e.fail(0x13, len(req) < 2):
            return e.outs
        sub = req[1] & 0x7F
        e.suppress = bool(req[1] & U.SUPPRESS_BIT)
        if e.fail(0x12, sub not in spec.subs):
            return e.outs
        # 0x7E: every documented sub-function is allowed in every session of its service
        _FIGURE_6[req[0]](e, sub)
    else:
        e.suppress = req[0] == 0x31 and len(req) >= 2 and bool(req[1] & U.SUPPRESS_BIT)
        _OWN_CHECKS[req[0]](e)
    return e.outs
