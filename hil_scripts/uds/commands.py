"""The tester's commands, as ``tcu-hil diag`` offers them and as a ``--diag`` script lists
them (one per line): each runs on a udsoncan Client and returns its result as data."""
from __future__ import annotations

import argparse
import shlex
import time

import numpy as np
from udsoncan.exceptions import TimeoutException, UnexpectedResponseException
from udsoncan.services import DiagnosticSessionControl as DSC, ECUReset as ER

from tcu.diag.routine import RESULT_NAMES, ROUTINE_ID

from hil_scripts.uds.client import BY_NAME_BY_ID, NegativeResponse, did_of, nrc_or_none, positive, read_dtcs, resync

SESSIONS = {"default": DSC.Session.defaultSession, "programming": DSC.Session.programmingSession,
            "extended": DSC.Session.extendedDiagnosticSession}
RESETS = {"hard": ER.ResetType.hardReset, "soft": ER.ResetType.softReset}


def add_commands(sub) -> None:
    p = sub.add_parser("dtc", help="read the DTCs with their freeze frames (0x19 0x02, 0x04)")
    p.add_argument("--mask", type=lambda x: int(x, 0), default=0x2F,
                   help="status mask (default 0x2F: failed now, this cycle, pending, confirmed or since the "
                        "last clear; 0xFF also lists DTCs whose tests have not run)")
    sub.add_parser("clear", help="clear all DTCs (0x14 0xFFFFFF)")
    p = sub.add_parser("read", help="read DIDs by name or number (0x22)")
    p.add_argument("dids", nargs="+", metavar="DID")
    p = sub.add_parser("write", help="write a calibration DID (extended session, unlocked first) (0x2E); "
                                     "a table as its values separated by commas, e.g. 8,11,18,28,30")
    p.add_argument("did", metavar="DID")
    p.add_argument("value", metavar="VALUE")
    p.add_argument("--no-unlock", action="store_true", help="enter the extended session but do not unlock (the TCU must refuse: 0x33)")
    p = sub.add_parser("session", help="change the diagnostic session (0x10)")
    p.add_argument("name", choices=sorted(SESSIONS))
    p = sub.add_parser("reset", help="ECUReset (0x11)")
    p.add_argument("kind", choices=sorted(RESETS))
    sub.add_parser("unlock", help="SecurityAccess level 1 (0x27), in the extended session")
    sub.add_parser("routine", help=f"run routine 0x{ROUTINE_ID:04X}, the neutral idle check (0x31)")
    p = sub.add_parser("wait", help="script only: wait until the TCU's SimTime (DID 0x0100) reaches T s")
    p.add_argument("t_s", type=float)
    p = sub.add_parser("poll", help="script only: read DIDs at HZ for SECONDS (a tester's steady load); "
                                    "response times and misses in the result")
    p.add_argument("hz", type=float)
    p.add_argument("seconds", type=float)
    p.add_argument("dids", nargs="+", metavar="DID")


class _ScriptParser(argparse.ArgumentParser):
    """Raises on a bad line instead of printing usage and exiting (subparsers use this class too)."""

    def error(self, message):
        raise ValueError(message)


def script_parser() -> argparse.ArgumentParser:
    p = _ScriptParser(prog="diag script", add_help=False)
    add_commands(p.add_subparsers(dest="cmd", required=True))
    return p


def parse_script(text: str, source: str) -> list[tuple[int, argparse.Namespace]]:
    """The script's commands (line number, args); a bad line is one error naming it."""
    p = script_parser()
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        words = shlex.split(line, comments=True)
        if not words:
            continue
        try:
            out.append((n, p.parse_args(words)))
        except (ValueError, SystemExit) as exc:
            raise ValueError(f"diag script {source} line {n}: expected a tcu-hil diag command "
                             f"(dtc, clear, read, write, session, reset, unlock, routine, wait, poll), got "
                             f"{line.strip()!r}" + (f" ({exc})" if isinstance(exc, ValueError) else "")) from None
    return out


def execute(client, args) -> dict:
    """Run one command; {'command', 'ok', 'nrc' or results, 'ms'}. A response that belongs to
    an earlier request (one that had timed out, answered late) is not this command's answer:
    the late answers are let in and dropped, and the command runs once more."""
    t0 = time.perf_counter()
    res = {"command": args.cmd}
    try:
        try:
            res.update(_run(client, args))
        except UnexpectedResponseException as exc:
            res["stale_responses"] = [str(exc)]
            resync(client)
            res.update(_run(client, args))
        res.setdefault("ok", True)
    except NegativeResponse as exc:
        res.update(ok=False, nrc=exc.code, error=str(exc))
    except UnexpectedResponseException as exc:
        res.update(ok=False, error=f"unexpected response twice: {exc}")
    res["ms"] = round((time.perf_counter() - t0) * 1000, 1)
    return res


def unlock(client) -> None:
    positive(client.change_session(SESSIONS["extended"]), "DiagnosticSessionControl extended")
    positive(client.unlock_security_access(1), "SecurityAccess")


def _run(client, a) -> dict:
    if a.cmd == "dtc":
        return {"dtcs": read_dtcs(client, a.mask)}
    if a.cmd == "clear":
        positive(client.clear_dtc(0xFFFFFF), "ClearDiagnosticInformation")
        return {}
    if a.cmd == "read":
        dids = [did_of(x) for x in a.dids]
        resp = positive(client.read_data_by_identifier([d.did for d in dids]), "ReadDataByIdentifier")
        return {"values": {BY_NAME_BY_ID[k]: v for k, v in resp.service_data.values.items()}}
    if a.cmd == "write":
        d = did_of(a.did)
        if a.no_unlock:
            positive(client.change_session(SESSIONS["extended"]), "DiagnosticSessionControl extended")
        else:
            unlock(client)
        value = write_value(d, a.value)
        resp = client.write_data_by_identifier(d.did, value)
        positive(resp, f"WriteDataByIdentifier {d.name}")
        return {"did": d.name, "value": list(value) if isinstance(value, tuple) else value}
    if a.cmd == "session":
        resp = positive(client.change_session(SESSIONS[a.name]), f"DiagnosticSessionControl {a.name}")
        return {"session": a.name, "p2_ms": resp.service_data.p2_server_max * 1000
                if resp.service_data.p2_server_max is not None else None}
    if a.cmd == "reset":
        positive(client.ecu_reset(RESETS[a.kind]), f"ECUReset {a.kind}")
        return {"reset": a.kind}
    if a.cmd == "unlock":
        unlock(client)
        return {}
    if a.cmd == "routine":
        positive(client.change_session(SESSIONS["extended"]), "DiagnosticSessionControl extended")
        resp = positive(client.start_routine(ROUTINE_ID), "RoutineControl start")
        raw = bytes(resp.service_data.routine_status_record or b"")
        status = RESULT_NAMES[raw[0]] if raw and raw[0] < len(RESULT_NAMES) else None
        return {"routine": f"0x{ROUTINE_ID:04X}", "result": status, "raw": raw.hex()}
    if a.cmd == "wait":
        while True:  # a TCU that does not answer (killed, restarting) is waited for too
            try:
                resp = positive(client.read_data_by_identifier([0x0100]), "ReadDataByIdentifier sim_time")
            except TimeoutException:
                continue
            if resp.service_data.values[0x0100] >= a.t_s:
                return {"sim_time_s": resp.service_data.values[0x0100]}
            time.sleep(0.005)
    if a.cmd == "poll":
        return _poll(client, a)
    raise ValueError(f"diag command {a.cmd!r}: unknown")


def write_value(d, text: str):
    """The value of a write from the command line: a number, or a table's numbers separated by
    commas (as many as the DID holds)."""
    try:
        vals = tuple(float(w) for w in str(text).split(","))
    except ValueError:
        vals = ()
    if len(vals) != d.count:
        what = f"{d.count} numbers separated by commas" if d.count > 1 else "a number"
        raise ValueError(f"diag write {d.name}: expected {what}, got {text!r}")
    return vals if d.count > 1 else vals[0]


def _poll(client, a) -> dict:
    if not (0 < a.hz <= 1000 and a.seconds > 0):
        raise ValueError(f"diag poll: expected 0 < HZ <= 1000 and SECONDS > 0, got {a.hz:g} {a.seconds:g}")
    dids = [did_of(x).did for x in a.dids]
    period = 1.0 / a.hz
    t_next = time.monotonic()
    t_end = t_next + a.seconds
    ms, timeouts, negative = [], 0, 0
    while t_next < t_end:
        t0 = time.monotonic()
        try:
            resp = client.read_data_by_identifier(dids)
            ms.append((time.monotonic() - t0) * 1000)
            negative += nrc_or_none(resp) is not None
        except TimeoutException:
            timeouts += 1
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            t_next = time.monotonic()  # behind: no burst to catch up
    q = np.percentile(ms, (50, 99)) if ms else (None, None)
    return {"requests": len(ms) + timeouts, "answered": len(ms), "timeouts": timeouts, "negative": negative,
            "rate_hz": round((len(ms) + timeouts) / a.seconds, 1),
            "response_ms": {"p50": None if q[0] is None else round(float(q[0]), 2),
                            "p99": None if q[1] is None else round(float(q[1]), 2),
                            "max": round(max(ms), 2) if ms else None}}


def format_result(r: dict) -> str:
    if not r.get("ok"):
        return f"{r['command']}: {r.get('error')}"
    if "dtcs" in r:
        if not r["dtcs"]:
            return "dtc: none"
        return "\n".join(f"dtc: {e['code']} ({e['dtc']}) status 0x{e['status']:02X} {','.join(e['status_bits'])}; "
                         f"{e['text']}; snapshot {e['snapshot']}" for e in r["dtcs"])
    body = {k: v for k, v in r.items() if k not in ("command", "ok", "ms", "line", "wall_s")}
    return f"{r['command']}: ok {body if body else ''}".rstrip()
