"""Fuzzing the TCU's diagnostic request path (hypothesis): any request payload, and any
frames on the request IDs, never crash the node, always get a positive response or a valid
NRC (or none where UDS says none), and never change a calibration value without an unlock."""
from __future__ import annotations

import can
from hypothesis import HealthCheck, given, settings, strategies as st

from tcu.diag.server import valid_response

from .uds_rig import Rig

SIDS = [0x10, 0x11, 0x14, 0x19, 0x22, 0x27, 0x2E, 0x31, 0x3E, 0x85, 0x23, 0x34, 0x00, 0xFF]
payloads = st.one_of(
    st.binary(min_size=1, max_size=40),
    st.tuples(st.sampled_from(SIDS), st.binary(max_size=12)).map(lambda t: bytes((t[0],)) + t[1]))

RIG = Rig(launch_delay_s=30.0)
RIG.run_until(0.05)
BASE = dict(RIG.node.diag.server.cal_values)
CONSTS = RIG.node.logic.arrays.c.copy()


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(payloads, min_size=1, max_size=12))
def test_any_request_sequence_gets_valid_answers_and_no_write_without_unlock(reqs):
    srv = RIG.node.diag.server
    srv.reset(hard=False)
    srv.security.locked_until_s = -1.0
    for p in reqs:
        functional = p[0] == 0x3E
        resp = srv.handle(p, 0.1, functional=functional)
        assert valid_response(p, resp), (p.hex(), resp)
        srv.reset_request = None  # a reset would be performed by the node; not here
    assert not srv.security.unlocked  # a random key matches one seed in 2^32
    assert srv.cal_values == BASE and not srv.cal_pending
    assert (RIG.node.logic.arrays.c == CONSTS).all()


frames = st.builds(lambda i, d: can.Message(arbitration_id=i, data=d, is_extended_id=False),
                   st.sampled_from([0x7E1, 0x7DF]), st.binary(max_size=8))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=1, max_size=30))
def test_any_frames_on_the_request_ids_never_crash_the_node(fs):
    node, sent = RIG.node, []
    for f in fs:
        node.receive(f, 0.1)
        for _ in range(8):
            node.diag_work(sent.append, 0.1)
    for _ in range(64):
        if not node.diag_work(sent.append, 0.1):
            break
    assert all(f.arbitration_id == 0x7E9 and len(f.data) == 8 for f in sent)
    assert node.diag.server.cal_values == BASE
    RIG.step()  # the node still steps


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from([0x0200, 0x0201, 0x0202, 0x0203, 0x0204, 0x0205, 0x0206, 0x0100, 0x1234]),
                          st.one_of(st.floats(width=32), st.binary(max_size=6))), min_size=1, max_size=10))
def test_unlocked_writes_only_ever_leave_a_calibration_the_logic_accepts(writes):
    import struct

    from tcu.diag.security import key_for_seed
    from tcu.diag.server import apply_cal_values
    srv = RIG.node.diag.server
    srv.reset(hard=True)
    srv.security.locked_until_s = -1.0
    srv.handle(b"\x10\x03", 0.1)
    seed = srv.handle(b"\x27\x01", 0.1)[2:]
    assert srv.handle(b"\x27\x02" + key_for_seed(seed), 0.1) == b"\x67\x02"
    for did, value in writes:
        data = struct.pack(">f", value) if isinstance(value, float) else value
        req = b"\x2E" + did.to_bytes(2, "big") + data
        resp = srv.handle(req, 0.1)
        assert valid_response(req, resp)
    cal = apply_cal_values(RIG.node.diag.base_cal, srv.cal_values)  # never raises
    RIG.node.set_calibration(cal)
    RIG.step()
    RIG.node.set_calibration(RIG.node.diag.base_cal)
    srv.reset(hard=True)
