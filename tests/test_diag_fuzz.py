"""Fuzzing the TCU's UDS server through the real ISO-TP path of the lockstep rig (tests/uds_rig.py:
a can-isotp tester on 0x7E1 / 0x7DF, the TCU node's transport, simulated time, no sleep), with
an independent oracle (tests/uds_oracle.py, written from ISO 14229-1 and docs/diagnostics.md,
not from tcu/diag) that says for every request what a conforming server must answer.

Properties: every request gets the answer ISO 14229-1 requires (a positive response with its
echo, or an acceptable NRC, or silence only where the suppress bit or functional addressing
allow it); the node never crashes and keeps stepping; a calibration is only ever changed by
an accepted write after an unlock, and only to values inside the documented write ranges.
The oracle is shown to fail: the same fuzz against deliberately broken servers must fail.

Hypothesis settings (derandomized: the same examples on every run, no flaky failure), and the
time each took here (2 shared cores, load average 9-11; user CPU was about half of that):
  the fuzz on the nominal plant (creeping in 1st gear, no shift)   100 examples, 7..14 actions  24-42 s
  the fuzz at standstill (9 degree grade: programming allowed)       6 examples, 12..24 actions 6-10 s
  unlocked writes and read-backs                                     40 examples, 2..10 actions  4-5 s
  five broken servers, each until its first failure                 <= 60 examples (1..3 run)  <1 s each
  frames on the request IDs                                         150 examples                  2 s
Simulated time advances only in the rig's 1 ms steps; a request that must get no answer costs
the 65 ms the client waits (P2 + the transfer tolerance). What the fuzz does not reach is
tested by example in tests/test_diag.py: the S3 timeout, a routine refused while driving, ECU
reset refused mid-shift, the lockout running out.
"""
from __future__ import annotations

import dataclasses
import re
import struct
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from plant_emulator.scenario import load_scenario

from . import uds_spec as U
from .uds_oracle import OracleError, UdsOracle, World
from .uds_rig import Rig

T = 0.001
FUZZ = dict(deadline=None, derandomize=True, database=None, report_multiple_bugs=False,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SPEED_TOL_RAD_S = 0.1  # a world fact this close to its threshold (over the last 30 ms) is "can't tell"
ROUTINE_SPEED_TOL_RAD_S = 0.5


# --- requests ------------------------------------------------------------------------------
def _mostly(documented, anything):
    """Three times in four a documented value, else anything."""
    return st.one_of(documented, documented, documented, anything)


def _sub(subs):
    """A sub-function byte: mostly a documented one; with or without the suppress bit."""
    return st.tuples(_mostly(st.sampled_from(sorted(subs)), st.integers(0, 0x7F)), st.booleans()).map(
        lambda t: t[0] | (U.SUPPRESS_BIT if t[1] else 0))


def _cat(*parts):
    return st.tuples(*parts).map(lambda t: b"".join(bytes([x]) if isinstance(x, int) else bytes(x) for x in t))


_did = _mostly(st.sampled_from(sorted(U.DIDS)), st.integers(0, 0xFFFF)).map(lambda d: d.to_bytes(2, "big"))
_f32 = st.one_of(st.floats(width=32), st.floats(-60000, 10000, width=32),
                 st.sampled_from([1.135, 454.0, 0.0306, -80.35, -53780.0, float("nan"), float("-inf")]))
def _in_range_values(d: int):
    """Values inside the write range (rounded to float32 when packed); a table's often in
    increasing order (breakpoints must be)."""
    spec = U.DIDS[d]
    v = st.floats(spec.lo, spec.hi)
    if spec.count == 1:
        return v.map(lambda x: struct.pack(">f", x))
    vs = st.lists(v, min_size=spec.count, max_size=spec.count)
    return st.one_of(vs, vs.map(sorted)).map(lambda xs: struct.pack(f">{spec.count}f", *xs))


_in_range_write = st.sampled_from(U.CAL_DIDS).flatmap(lambda d: _in_range_values(d).map(
    lambda raw: d.to_bytes(2, "big") + raw))
_any_write = st.tuples(_did, st.one_of(_f32.map(lambda v: struct.pack(">f", v)), st.binary(max_size=6))).map(
    b"".join)
_dtc = _mostly(st.sampled_from(sorted(U.DTCS)), st.integers(0, 0xFFFFFF)).map(lambda n: n.to_bytes(3, "big"))
_rid = _mostly(st.just(U.ROUTINE_ID), st.integers(0, 0xFFFF)).map(lambda n: n.to_bytes(2, "big"))

WELL_FORMED = st.one_of(
    _cat(st.just(0x10), _sub({1, 2, 3})),
    _cat(st.just(0x3E), _sub({0})),
    _cat(st.just(0x22), st.lists(_did, min_size=1, max_size=4).map(b"".join)),
    _cat(st.just(0x2E), st.one_of(_in_range_write, _any_write)),
    _cat(st.just(0x27), _sub({1})),
    _cat(st.just(0x27), _sub({2}), st.binary(min_size=4, max_size=4)),
    _cat(st.just(0x19), _sub({1, 2}), st.integers(0, 255)),
    _cat(st.just(0x19), _sub({4}), _dtc, st.sampled_from([0x01, 0xFF, 0x00, 0x02])),
    _cat(st.just(0x19), _sub({0x0A})),
    _cat(st.just(0x14), _mostly(st.just(b"\xff\xff\xff"), _dtc)),
    _cat(st.just(0x85), _sub({1, 2})),
    _cat(st.just(0x11), _sub({1, 3})),
    _cat(st.just(0x31), _sub({1, 2, 3}), _rid),
    # the deeper paths, once the opener has reached them: a write that may pass, the routine
    _cat(st.just(0x2E), _in_range_write),
    st.sampled_from([b"\x31\x01\x03\x01", b"\x31\x81\x03\x01", b"\x31\x03\x03\x01"]),
)
OTHER_SIDS = [0x00, 0x01, 0x23, 0x28, 0x2F, 0x34, 0x3D, 0x50, 0x7E, 0x7F, 0x83, 0x86, 0xBA, 0xFF]


@st.composite
def _malformed(draw):
    """A well-formed request cut short or with bytes added."""
    p = draw(WELL_FORMED)
    if draw(st.booleans()):
        return p[:draw(st.integers(1, max(1, len(p) - 1)))]
    return p + draw(st.binary(min_size=1, max_size=3))


PAYLOADS = st.one_of(
    WELL_FORMED, WELL_FORMED, WELL_FORMED, _malformed(),
    _cat(st.sampled_from(sorted(U.SERVICES) + OTHER_SIDS), st.binary(max_size=10)),
    st.binary(min_size=1, max_size=24))


@st.composite
def _action(draw):
    kind = draw(st.sampled_from(["req"] * 10 + ["key", "wait"]))
    if kind == "wait":  # the plant moves on a little
        return ("wait", draw(st.sampled_from([0.01, 0.05])))
    if kind == "key":  # sendKey with the key of the last seed seen (the tester's job)
        return ("key", draw(st.booleans()), draw(st.booleans()))
    p = draw(PAYLOADS)
    return ("req", p, len(p) <= 7 and draw(st.booleans()))  # functional requests are single frames


EXTENDED = [("req", b"\x10\x03", False)]
UNLOCK = EXTENDED + [("req", b"\x27\x01", False), ("key", False, False)]
PROGRAMMING = [("req", b"\x10\x02", False)]


def programs(max_size: int, openers=((), EXTENDED, UNLOCK)):
    """An opener (to reach the extended session, or unlock), then max_size/2 .. max_size actions."""
    return st.tuples(st.sampled_from(openers), st.lists(_action(), min_size=max_size // 2,
                                                        max_size=max_size)).map(lambda t: list(t[0]) + t[1])


# --- the client ----------------------------------------------------------------------------
def world_of(rig: Rig) -> World:
    """The document's conditions from the plant's truth over the last 30 ms (the TCU sees the
    output speed 10 ms at a time, a step late): True / False, None too close to tell."""
    v = [abs(x) for x in list(rig.output_speeds)[-30:]] or [0.0]

    def below(limit, tol):
        return True if max(v) < limit - tol else False if min(v) > limit + tol else None
    return World(standstill=below(U.PROGRAMMING_STANDSTILL_RAD_S, SPEED_TOL_RAD_S),
                 routine_speed_ok=below(U.ROUTINE_MAX_OUTPUT_RAD_S, ROUTINE_SPEED_TOL_RAD_S))


def drive(rig: Rig, actions, oracle: UdsOracle) -> None:
    seed = b"\0\0\0\0"
    for a in actions:
        if a[0] == "wait":
            rig.run_until(rig.k * T + a[1])
            continue
        if a[0] == "key":
            payload, functional = bytes((0x27, 0x82 if a[2] else 0x02)) + U.key_for(seed), a[1]
        else:
            payload, functional = a[1], a[2]
        world = world_of(rig)
        t0, responses, stray = rig.exchange(payload, functional=functional)
        assert stray is None, f"a response no request asked for, before {payload.hex(' ')}: {stray.hex(' ')}"
        oracle.judge(payload, functional, t0, responses, world)
        for _, p in responses:
            if p[:2] == b"\x67\x01" and len(p) == 6 and p[2:] != b"\0\0\0\0":
                seed = p[2:]


NOMINAL = dataclasses.replace(load_scenario("nominal"), driver=dataclasses.replace(
    load_scenario("nominal").driver, launch_delay_s=30.0))  # creeps in 1st gear, never shifts
# a 9 degree grade holds the creeping vehicle near standstill (|output| < 0.1 rad/s from ~1.5 s)
STANDSTILL = dataclasses.replace(NOMINAL, road=dataclasses.replace(NOMINAL.road, grade_deg=9.0))


def fresh_rig(params=NOMINAL, start_s=0.05) -> Rig:
    rig = Rig(params=params, max_duration_s=60.0)
    rig.run_until(start_s)
    rig.constants_at_start = rig.node.logic.arrays.c.copy()
    rig.tables_at_start = (rig.node.logic.arrays.tx.copy(), rig.node.logic.arrays.ty.copy())
    return rig


def fuzz_once(actions, *, params=NOMINAL, start_s=0.05, breaker=None) -> tuple[Rig, UdsOracle]:
    rig = fresh_rig(params, start_s)
    if breaker is not None:
        breaker(rig.node.diag.server)
    oracle = UdsOracle(now_s=rig.k * T)
    drive(rig, actions, oracle)
    return rig, oracle


def _check_node_after(rig: Rig, oracle: UdsOracle) -> None:
    srv = rig.node.diag.server
    for name, value in srv.cal_values.items():  # the documented write ranges, as printed
        spec = next(d for d in U.DIDS.values() if d.name == name)
        tol = U.RANGE_PRINT_RTOL
        for v in (value if spec.count > 1 else (value,)):
            assert spec.lo - abs(spec.lo) * tol <= v <= spec.hi + abs(spec.hi) * tol, (name, value)
    if not oracle.wrote:  # no accepted write: the RAM calibration is the file's, and the logic's
        assert srv.cal_values == srv.base_cal_values
        assert (rig.node.logic.arrays.c == rig.constants_at_start).all()
        assert all((a == b).all() for a, b in zip((rig.node.logic.arrays.tx, rig.node.logic.arrays.ty),
                                                  rig.tables_at_start))
    for _ in range(20):  # a written calibration is taken at IDLE: the logic must run with it
        assert rig.step()


# --- the properties ------------------------------------------------------------------------
@settings(max_examples=100, **FUZZ)
@given(programs(14))
def test_every_request_gets_the_answer_iso_14229_requires(actions):
    rig, oracle = fuzz_once(actions)
    _check_node_after(rig, oracle)


@settings(max_examples=6, **FUZZ)
@given(programs(24, openers=(PROGRAMMING, PROGRAMMING + [("req", b"\x27\x01", False), ("key", False, False)],
                             UNLOCK)))
def test_at_standstill_with_the_programming_session(actions):
    rig = fresh_rig(STANDSTILL, 1.6)
    assert world_of(rig).standstill, "the 9 degree grade no longer holds the creeping vehicle"
    oracle = UdsOracle(now_s=rig.k * T)
    drive(rig, actions, oracle)
    _check_node_after(rig, oracle)


_writes = st.lists(st.one_of(
    _cat(st.just(0x2E), st.one_of(_in_range_write, _in_range_write, _any_write)).map(lambda p: ("req", p, False)),
    # functionally addressed: single frames only (ISO 15765-2; the tester's stack would wait for
    # a flow control that a functional first frame never gets): a table's write is 23 bytes
    _cat(st.just(0x2E), _in_range_write).filter(lambda p: len(p) <= 7).map(lambda p: ("req", p, True)),
    st.lists(st.sampled_from(U.CAL_DIDS), min_size=1, max_size=3).map(
        lambda ds: ("req", b"\x22" + b"".join(d.to_bytes(2, "big") for d in ds), False))), min_size=2, max_size=10)


@settings(max_examples=40, **FUZZ)
@given(_writes)
def test_unlocked_writes_read_back_and_leave_a_calibration_the_logic_runs(actions):
    rig, oracle = fuzz_once(UNLOCK + actions)
    _check_node_after(rig, oracle)
    assert len(oracle.states) == 1, oracle.states  # writes and reads leave the server no choice
    (state,) = oracle.states
    for did, raw in zip(U.CAL_DIDS, state.cal):  # what the oracle saw accepted or read is in the server's RAM
        if raw is not None:
            spec, value = U.DIDS[did], rig.node.diag.server.cal_values[U.DIDS[did].name]
            assert struct.pack(f">{spec.count}f", *(value if spec.count > 1 else (value,))) == raw, hex(did)


# --- the oracle can fail -------------------------------------------------------------------
def never_answers(srv):
    srv.handle = lambda payload, now_s, functional=False: None


def answers_positive(srv):
    real = srv.handle

    def handle(payload, now_s, functional=False):
        r = real(payload, now_s, functional)
        return r if r is not None and r[0] != 0x7F else bytes(((payload[0] + 0x40) & 0xFF,)) + payload[1:3]
    srv.handle = handle


def ignores_suppress_bit(srv):
    from tcu.diag.services import SERVICES  # the broken server is the server, with one rule dropped
    real = srv.handle

    def handle(payload, now_s, functional=False):
        svc = SERVICES.get(payload[0])
        if svc is not None and svc.has_sub and len(payload) > 1:
            payload = payload[:1] + bytes((payload[1] & 0x7F,)) + payload[2:]
        return real(payload, now_s, functional)
    srv.handle = handle


def answers_functional_nrcs(srv):
    real = srv.handle
    srv.handle = lambda payload, now_s, functional=False: real(payload, now_s, False)


def takes_physical_for_functional(srv):
    real = srv.handle
    srv.handle = lambda payload, now_s, functional=False: real(payload, now_s, True)


@pytest.mark.parametrize("breaker, rules", [pytest.param(b, r, id=b.__name__) for b, r in (
    (never_answers, {"silence"}),
    (answers_positive, {"positive-instead-of-nrc", "suppress"}),
    (ignores_suppress_bit, {"suppress"}),
    (answers_functional_nrcs, {"functional"}),
    (takes_physical_for_functional, {"silence"}))])
def test_the_oracle_fails_a_broken_server(breaker, rules):
    """The fuzz above, against a server with one rule broken: the oracle must fail it, for that rule."""
    @settings(max_examples=60, phases=[Phase.generate], **FUZZ)
    @given(programs(14))
    def fuzz(actions):
        fuzz_once(actions, breaker=breaker)

    with pytest.raises(OracleError) as exc:
        fuzz()
    assert exc.value.rule in rules, exc.value


# --- the transcription ---------------------------------------------------------------------
def test_the_oracles_spec_is_the_documents():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "diagnostics.md").read_text()
    names = {"all": U.ALL_SESSIONS, "default": {U.DEFAULT}, "extended": {U.EXTENDED},
             "programming": {U.PROGRAMMING}}
    services = {int(m[1], 16): set().union(*(names[w.strip()] for w in m[2].split(",")))
                for m in re.finditer(r"^\| (0x[0-9A-F]{2}) \| \w+ \| ([a-z, ]+) \|", doc, re.M)}
    assert services == {sid: set(s.sessions) for sid, s in U.SERVICES.items()}
    dids = {int(m[1], 16): (m[2], m[3], int(m[4]), m[5].strip())
            for m in re.finditer(r"^\| (0x[0-9A-F]{4}) \| (\w+) \| (\w+) \| (\d+) \|.*\| ([^|]*) \|$", doc, re.M)}
    assert dids == {d.did: (d.name, d.kind, d.size, f"{d.lo:g} .. {d.hi:g}" if d.kind == "cal" else "")
                    for d in U.DIDS.values()}
    dtcs = {int(m[2], 16): m[1] for m in re.finditer(r"^\| ([PU]\d{4}) \| (0x[0-9A-F]{6}) \|", doc, re.M)}
    assert dtcs == U.DTCS


# --- frames, not requests ------------------------------------------------------------------
frames = st.builds(lambda i, d: can.Message(arbitration_id=i, data=d, is_extended_id=False),
                   st.sampled_from([0x7E1, 0x7DF]), st.binary(max_size=8))


_FRAME_RIG = []


@settings(max_examples=150, **FUZZ)
@given(st.lists(frames, min_size=1, max_size=30))
def test_any_frames_on_the_request_ids_never_crash_the_node(fs):
    if not _FRAME_RIG:  # one rig for all examples: what one leaves half-received, the next must cope with
        _FRAME_RIG.append(fresh_rig())
    rig = _FRAME_RIG[0]
    node, sent = rig.node, []
    for f in fs:
        node.receive(f, rig.k * T)
        for _ in range(8):
            node.diag_work(sent.append, rig.k * T)
    for _ in range(64):
        if not node.diag_work(sent.append, rig.k * T):
            break
    assert all(f.arbitration_id == 0x7E9 and len(f.data) == 8 for f in sent)
    # ISO 15765-2: functional addressing is single frames only; no flow control answers a
    # first frame on 0x7DF
    physical_first_frames = sum(f.arbitration_id == 0x7E1 and len(f.data) > 0 and f.data[0] >> 4 == 1 for f in fs)
    assert sum(f.data[0] >> 4 == 3 for f in sent) <= physical_first_frames
    assert node.diag.server.cal_values == node.diag.server.base_cal_values
    assert rig.step()  # the node still steps
