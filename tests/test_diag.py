"""The TCU's UDS server through its ISO-TP transport, in the in-memory lockstep rig (tests/
uds_rig.py: plant, TCU node, a can-isotp tester stack; simulated time, no bus). Responses
are interpreted by udsoncan's own service classes, as its client would."""
from __future__ import annotations

import struct

import pytest
from udsoncan import Response
from udsoncan.services import (ClearDiagnosticInformation, DiagnosticSessionControl, ReadDataByIdentifier,
                               ReadDTCInformation, SecurityAccess)

from tcu.calibration import load_calibration
from tcu.diag.dtc_memory import CDTC, PDTC, TFSLC
from tcu.diag.security import key_for_seed
from tcu.phases import ShiftPhase

from .uds_rig import Rig

SPEEDS_ID = 0xA0


def nrc(raw: bytes) -> int | None:
    r = Response.from_payload(raw)
    return None if r.positive else r.code


def extended_unlocked(rig: Rig) -> None:
    assert rig.request(b"\x10\x03")[0] == 0x50
    seed = rig.request(b"\x27\x01")[2:]
    assert rig.request(b"\x27\x02" + key_for_seed(seed)) == b"\x67\x02"


@pytest.fixture
def rig():
    r = Rig()
    r.run_until(0.05)
    return r


def test_identification_and_session_as_udsoncan_reads_them(rig):
    from hil_scripts.uds.client import client_config
    cfg = client_config()
    raw = rig.request(b"\x22\xF1\x90\xF1\x95\xF1\x86")
    resp = Response.from_payload(raw)
    ReadDataByIdentifier.interpret_response(resp, [0xF190, 0xF195, 0xF186], cfg["data_identifiers"])
    assert resp.service_data.values[0xF190] == "WTCUHIL0000000001"
    assert resp.service_data.values[0xF186] == "default"
    resp = Response.from_payload(rig.request(b"\x10\x03"))
    DiagnosticSessionControl.interpret_response(resp, standard_version=2013)
    assert (resp.service_data.p2_server_max, resp.service_data.p2_star_server_max) == (0.05, 5.0)
    assert rig.request(b"\x22\xF1\x86")[-1] == 3


def test_s3_timeout_returns_to_default_and_tester_present_keeps_the_session():
    rig = Rig(launch_delay_s=30.0)  # no shift: the rig runs to its 12 s
    rig.request(b"\x10\x03")
    for _ in range(3):  # TesterPresent every 2 s (simulated) keeps it
        rig.run_until(rig.k * 0.001 + 2.0)
        assert rig.request(b"\x3E\x80", max_steps=5) is None  # suppress-positive-response: no answer
    assert rig.request(b"\x22\xF1\x86")[-1] == 3
    rig.run_until(rig.k * 0.001 + 5.2)
    assert rig.request(b"\x22\xF1\x86")[-1] == 1


def test_dtc_set_by_a_speed_timeout_with_snapshot_then_cleared():
    rig = Rig()
    rig.drop = lambda f, k: f.arbitration_id == SPEEDS_ID and 500 <= k < 550  # stop:PLANT_Speeds@0.5s+50ms
    rig.run_until(0.7)
    cfg = {"data_identifiers": __import__("hil_scripts.uds.client", fromlist=["x"]).client_config()["data_identifiers"]}
    resp = Response.from_payload(rig.request(b"\x19\x02\x2F"))
    ReadDTCInformation.interpret_response(resp, subfunction=2)
    found = {d.id: d.status.get_byte_as_int() for d in resp.service_data.dtcs}
    assert 0x071700 in found, found
    assert found[0x071700] & (TFSLC | PDTC | CDTC) == TFSLC | PDTC | CDTC
    resp = Response.from_payload(rig.request(b"\x19\x04\x07\x17\x00\x01"))
    ReadDTCInformation.interpret_response(resp, subfunction=4, dtc_snapshot_did_size=2,
                                          didconfig=cfg["data_identifiers"])
    snap = {s.did: s.data for s in resp.service_data.dtcs[0].snapshots}
    # first failure: the timeout is judged 3.5 periods after the last frame; evaluated at 10 ms
    assert 0.503 <= snap[0x0100] <= 0.52 and snap[0x0101] == 1 and snap[0x0103] == "fault"
    assert snap[0x0104] > 10.0  # the turbine was turning (held last valid value)
    resp = Response.from_payload(rig.request(b"\x14\xFF\xFF\xFF"))
    ClearDiagnosticInformation.interpret_response(resp)
    assert rig.request(b"\x19\x02\x2F") == b"\x59\x02\x7F"
    assert rig.request(b"\x19\x01\x2F") == b"\x59\x01\x7F\x01\x00\x00"


def test_security_access_attempts_lockout_and_write():
    rig = Rig(launch_delay_s=30.0)
    assert nrc(rig.request(b"\x2E\x02\x00" + struct.pack(">f", 20.0))) == 0x7F  # default session
    rig.request(b"\x10\x03")
    assert nrc(rig.request(b"\x2E\x02\x00" + struct.pack(">f", 20.0))) == 0x33  # locked
    assert nrc(rig.request(b"\x27\x02\x00\x00\x00\x00")) == 0x24  # key before seed
    codes = []
    for _ in range(3):
        rig.request(b"\x27\x01")
        codes.append(nrc(rig.request(b"\x27\x02\xDE\xAD\xBE\xEF")))
    assert codes == [0x35, 0x35, 0x36]
    assert nrc(rig.request(b"\x27\x01")) == 0x37
    rig.run_until(rig.k * 0.001 + 4.0)
    rig.request(b"\x3E\x00")  # keeps the extended session (S3)
    rig.run_until(rig.k * 0.001 + 4.0)
    rig.request(b"\x3E\x00")
    rig.run_until(rig.k * 0.001 + 2.5)  # 10.5 s after the lockout started
    seed = rig.request(b"\x27\x01")[2:]
    resp = Response.from_payload(rig.request(b"\x27\x02" + key_for_seed(seed)))
    SecurityAccess.interpret_response(resp, mode=SecurityAccess.Mode.SendKey)
    assert resp.positive
    assert nrc(rig.request(b"\x2E\x02\x00" + struct.pack(">f", float("nan")))) == 0x31
    assert nrc(rig.request(b"\x2E\x02\x00" + struct.pack(">f", 9999.0))) == 0x31  # outside 1.135..454 (the default 22.7 /20 .. x20)
    assert nrc(rig.request(b"\x2E\x02\x02" + struct.pack(">f", 0.0))) == 0x31  # h: the envelope is 22.7..9080
    assert nrc(rig.request(b"\x2E\x02\x00\x00")) == 0x13
    assert nrc(rig.request(b"\x2E\x01\x04" + struct.pack(">h", 5))) == 0x31  # live data: not writable
    assert rig.request(b"\x2E\x02\x00" + struct.pack(">f", 20.0)) == b"\x6E\x02\x00"
    assert struct.unpack(">f", rig.request(b"\x22\x02\x00")[3:])[0] == 20.0


def run_shift(write_at_s=None, cal=None, value=20.0):
    rig = Rig(cal=cal)
    if write_at_s is not None:
        rig.run_until(write_at_s)
        extended_unlocked(rig)
        assert rig.request(b"\x2E\x02\x00" + struct.pack(">f", value)) == b"\x6E\x02\x00"
    while rig.step():
        pass
    return rig


def test_a_written_gain_is_used_from_the_next_shift_exactly_as_if_calibrated():
    written = run_shift(write_at_s=1.0)
    cal20 = load_calibration().replace(slip_controller={"kappa1_per_s": 20.0})
    calibrated = run_shift(cal=cal20)
    default = run_shift()
    a, b, c = (r.node.log.column("slip_error_rad_s") for r in (written, calibrated, default))
    assert written.node.shift_completed and calibrated.node.shift_completed
    assert a.shape == b.shape and (a == b).all()  # bit for bit: the same gain from the shift's start
    assert abs(abs(a).max() - abs(c).max()) > 0.05  # and it is a different gain than the default
    w = written.node.diag.server.writes[0]
    assert w["written_s"] < 1.1 and w["applied_s"] is not None and w["applied_s"] < 2.6


def test_a_gain_written_mid_shift_waits_for_the_shift_to_end():
    rig = Rig()
    rig.run_until(2.95)  # in the inertia phase
    assert rig.node.logic.phase == ShiftPhase.INERTIA
    extended_unlocked(rig)
    assert rig.request(b"\x2E\x02\x00" + struct.pack(">f", 20.0)) == b"\x6E\x02\x00"
    assert rig.request(b"\x22\x01\x10")[-1] == 1  # pending
    while rig.step():
        pass
    default = run_shift()
    assert (rig.node.log.column("slip_error_rad_s") == default.node.log.column("slip_error_rad_s")).all()
    assert rig.node.diag.server.writes[0]["applied_s"] > 3.3  # after lock-up


# --- the shift schedule's tables and guards over UDS (docs/shift-schedule.md) ----------------
UP_LINE_HIGH = (80.0, 85.0, 90.0, 100.0, 105.0)  # 2nd gear well below it: 2->1 wanted
DOWN_LINE_HIGH = (60.0, 65.0, 70.0, 90.0, 95.0)  # 4 km/h or more below UP_LINE_HIGH


def _write(rig, name, value):
    from tcu.diag.dids import BY_NAME
    d = BY_NAME[name]
    return rig.request(b"\x2E" + d.did.to_bytes(2, "big") + d.encode(value))


def _read(rig, name):
    from tcu.diag.dids import BY_NAME
    d = BY_NAME[name]
    resp = rig.request(b"\x22" + d.did.to_bytes(2, "big"))
    assert resp[:3] == b"\x62" + d.did.to_bytes(2, "big"), resp
    return d.decode(resp[3:])


def test_every_shift_schedule_field_and_the_up_line_have_a_did():
    import dataclasses

    from tcu.diag.dids import CAL_DIDS
    from tcu.shift_schedule import ShiftSchedule
    keys = {d.cal_key for d in CAL_DIDS}
    assert {f"shift_schedule.{f.name}" for f in dataclasses.fields(ShiftSchedule)} <= keys
    assert {"shift.upshift_throttle_pct", "shift.upshift_speed_kmh"} <= keys


def test_shift_lines_read_and_write_checked_like_a_file(rig):
    from tcu.shift_schedule import load_shift_schedule
    shipped = load_shift_schedule()
    assert _read(rig, "downshift_speed_kmh") == shipped.downshift_speed_kmh
    assert _read(rig, "upshift_speed_kmh") == load_calibration().shift.upshift_speed_kmh
    assert _read(rig, "min_time_in_gear_s") == shipped.min_time_in_gear_s
    assert nrc(_write(rig, "downshift_speed_kmh", DOWN_LINE_HIGH)) == 0x7F  # default session
    extended_unlocked(rig)
    # the down line within 4 km/h of (here: above) the up line at 90 %: the schedule's hysteresis check
    assert nrc(_write(rig, "downshift_speed_kmh", (8.0, 11.0, 18.0, 37.0, 30.0))) == 0x31
    assert nrc(_write(rig, "downshift_pedal_pct", (0.0, 50.0, 20.0, 90.0, 100.0))) == 0x31  # not increasing
    assert nrc(_write(rig, "upshift_speed_kmh", (15.0, 18.0, 28.0, 40.0, 301.0))) == 0x31  # out of range
    assert nrc(_write(rig, "kickdown_pedal_pct", 101.0)) == 0x31
    assert nrc(rig.request(b"\x2E\x02\x13" + struct.pack(">f", 20.0))) == 0x13  # one value for a table of 5
    assert _read(rig, "downshift_speed_kmh") == shipped.downshift_speed_kmh  # nothing refused was kept
    # in order: the up line first, so that the down line fits under it
    assert nrc(_write(rig, "downshift_speed_kmh", DOWN_LINE_HIGH)) == 0x31
    assert _write(rig, "upshift_speed_kmh", UP_LINE_HIGH) == b"\x6E\x02\x11"
    assert _write(rig, "downshift_speed_kmh", DOWN_LINE_HIGH) == b"\x6E\x02\x13"
    assert _read(rig, "downshift_speed_kmh") == DOWN_LINE_HIGH
    assert _write(rig, "hunting_window_s", 1.5) == b"\x6E\x02\x22"


def _gears_and_reasons(rig, until_s):
    from tcu import core
    out = []
    while rig.k * 0.001 < until_s and rig.step():
        o = rig.node.logic.out[0]
        out.append((rig.k * 0.001, int(o[core.O.current_gear]), int(o[core.O.requested_gear]),
                    int(o[core.O.shift_reason])))
    return out


def test_shift_lines_written_mid_shift_take_effect_at_the_next_shift_and_ask_for_1st():
    from tcu import core
    from tcu.phases import ShiftReason
    rig = Rig(after_shift_s=-1, max_duration_s=8.0)
    rig.run_until(2.95)  # in the 1->2 upshift's inertia phase
    assert rig.node.logic.phase == ShiftPhase.INERTIA
    extended_unlocked(rig)
    for name, value in (("upshift_speed_kmh", UP_LINE_HIGH), ("downshift_speed_kmh", DOWN_LINE_HIGH),
                        ("hunting_window_s", 1.5)):
        assert _write(rig, name, value)[0] == 0x6E
    old_down = rig.node.logic.arrays.ty[0, core.T_DOWN].copy()
    applied_k = None
    while applied_k is None and rig.step():
        if not (rig.node.logic.arrays.ty[0, core.T_DOWN] == old_down).all():
            applied_k = rig.k
            assert rig.node.logic.phase == ShiftPhase.IDLE and rig.node.logic.out[0][core.O.current_gear] == 2
    assert applied_k is not None and applied_k * 0.001 > 3.3  # after the lock-up, not within the shift
    assert rig.node.schedule.downshift_speed_kmh == DOWN_LINE_HIGH
    assert tuple(rig.node.logic.arrays.ty[0, core.T_UP, :5]) == UP_LINE_HIGH
    shift_end_s = applied_k * 0.001
    rows = _gears_and_reasons(rig, 7.0)
    asked = [t for t, gear, req, why in rows if req == 1 and why == ShiftReason.DOWN_LINE]
    min_time = [t for t, gear, req, why in rows if why == ShiftReason.HELD_MIN_TIME]
    hunting = [t for t, gear, req, why in rows if why == ShiftReason.HELD_HUNTING]
    # 2nd at ~45 km/h, below the new down line at 90 % pedal (90 km/h): 2->1 wanted at once, held
    # for the minimum time in gear (1 s), then as hunting (the opposite of the last shift, pedal
    # steady) up to the written 1.5 s window; to the step (1 ms)
    assert min_time and min_time[0] - shift_end_s < 0.002 and abs(min_time[-1] - shift_end_s - 1.0) < 0.002
    assert hunting and abs(hunting[-1] - shift_end_s - 1.5) < 0.002, (shift_end_s, hunting[-1:])
    assert asked and abs(asked[0] - shift_end_s - 1.5) < 0.002, (shift_end_s, asked[:1])
    # the same run without the writes: 2nd is kept (the shipped down line is far below)
    default = Rig(after_shift_s=-1, max_duration_s=8.0)
    assert {req for t, gear, req, why in _gears_and_reasons(default, 7.0) if t > 3.5} == {2}


def test_nrcs_for_what_the_tcu_does_not_do(rig):
    assert nrc(rig.request(b"\x23\x00")) == 0x11  # ReadMemoryByAddress: not supported
    assert nrc(rig.request(b"\x10\x05")) == 0x12
    assert nrc(rig.request(b"\x10")) == 0x13
    assert nrc(rig.request(b"\x22\xF1")) == 0x13
    assert nrc(rig.request(b"\x22\x12\x34")) == 0x31
    assert nrc(rig.request(b"\x19\x06\x07\x17\x00\x01")) == 0x12
    assert nrc(rig.request(b"\x19\x04\x01\x02\x03\x01")) == 0x31
    assert nrc(rig.request(b"\x14\x12\x34\x56")) == 0x31
    assert nrc(rig.request(b"\x85\x02")) == 0x7F  # extended session only
    assert nrc(rig.request(b"\x31\x01\x03\x01")) == 0x7F
    assert nrc(rig.request(b"\x11\x02")) == 0x12
    # functional requests: no NRC 0x11/0x12/0x31/0x7E/0x7F, positive responses as usual
    assert rig.request(b"\x23\x00", functional=True, max_steps=50) is None
    assert rig.request(b"\x22\xF1\x86", functional=True) == b"\x62\xF1\x86\x01"


def test_iso_14229_order_and_echoes_the_fuzz_oracle_found(rig):
    """Each answer here was wrong before the oracle of test_diag_fuzz caught it."""
    import can
    assert rig.request(b"\x10\x05\x00") == b"\x7F\x10\x12"  # Figure 6: sub-function before exact length (was 0x13)
    assert rig.request(b"\x3E\x01\x00") == b"\x7F\x3E\x12"
    assert rig.request(b"\x11\x02\x00") == b"\x7F\x11\x12"
    assert rig.request(b"\x19\x82\xFF", max_steps=60) is None  # the suppress bit (was 0x12)
    assert rig.request(b"\x19\x02\xFF")[:3] == b"\x59\x02\x7F"
    rig.request(b"\x10\x03")
    assert rig.request(b"\x27\x02\xAA") == b"\x7F\x27\x24"  # a key without a seed: sequence first (was 0x13)
    assert rig.request(b"\x31\x81\x03\x01")[:4] == b"\x71\x01\x03\x01"  # the echo without bit 7 (was 71 81)
    n = len(rig.sent_by_tcu)  # a first frame on the functional ID draws no flow control (ISO 15765-2)
    rig.node.receive(can.Message(arbitration_id=0x7DF, data=b"\x10\x09\x22\xF1\x90\xF1\x8C\xF1",
                                 is_extended_id=False), rig.k * 0.001)
    for _ in range(5):
        rig.step()
    assert rig.sent_by_tcu[n:] == []


def test_control_dtc_setting_off_freezes_the_memory():
    rig = Rig()
    rig.run_until(0.3)
    rig.request(b"\x10\x03")
    assert rig.request(b"\x85\x02") == b"\xC5\x02"
    rig.drop = lambda f, k: f.arbitration_id == SPEEDS_ID and 400 <= k < 450
    rig.run_until(0.6)
    assert rig.request(b"\x19\x02\x2F") == b"\x59\x02\x7F"
    assert rig.request(b"\x85\x01") == b"\xC5\x01"


def test_ecu_reset_hard_restarts_the_logic_and_a_new_operation_cycle():
    rig = Rig()
    rig.run_until(1.0)
    extended_unlocked(rig)
    rig.request(b"\x2E\x02\x00" + struct.pack(">f", 20.0))
    assert nrc(rig.request(b"\x11\x01")) is None
    assert rig.node.diag.memory.operation_cycle == 2
    assert rig.request(b"\x22\xF1\x86")[-1] == 1  # default session again
    shipped = load_calibration().slip_controller.kappa1_per_s  # the RAM calibration is gone
    assert rig.request(b"\x22\x02\x00")[3:] == struct.pack(">f", shipped)
    assert rig.node.cal.slip_controller.kappa1_per_s == shipped
    assert rig.node.diag.resets[0]["kind"] == "hard"
    while rig.step():
        pass
    assert rig.node.shift_completed


def test_ecu_reset_refused_mid_shift():
    rig = Rig()
    rig.run_until(2.9)
    assert nrc(rig.request(b"\x11\x01")) == 0x22


def test_routine_neutral_idle_check_pending_then_passed():
    rig = Rig(launch_delay_s=3.0)
    rig.run_until(0.5)
    rig.request(b"\x10\x03")
    rig.tester.send(b"\x31\x01\x03\x01")
    rig.tester.process()
    seen, k0 = [], rig.k
    while len(seen) < 2 and rig.k < k0 + 2000:
        rig.step()
        r = rig.tester.recv()
        if r is not None:
            seen.append((bytes(r), rig.k - k0))
    assert seen[0][0] == b"\x7F\x31\x78"  # response pending at once
    final, steps = seen[1]
    status, turbine, engine, t_ms = struct.unpack(">BhhH", final[4:])
    assert final[:4] == b"\x71\x01\x03\x01" and status == 1 and steps > 20
    assert turbine >= 0.7 * engine and 20 <= t_ms <= 1000
    assert rig.request(b"\x31\x03\x03\x01")[4] == 1  # results, again


def test_routine_refused_while_driving():
    rig = Rig()
    rig.run_until(1.5)
    rig.request(b"\x10\x03")
    assert nrc(rig.request(b"\x31\x01\x03\x01")) == 0x22
    assert nrc(rig.request(b"\x31\x03\x03\x01")) == 0x24  # never run


def test_unpadded_and_padded_requests_and_padded_responses():
    for padding in (None, 0xAA):
        rig = Rig(padding=padding)
        rig.run_until(0.02)
        assert rig.request(b"\x22\xF1\x8C").startswith(b"\x62\xF1\x8CTCUHIL-000001")  # 19 bytes: 3 frames
        assert all(len(f.data) == 8 and f.arbitration_id == 0x7E9 for f in rig.sent_by_tcu)
        assert rig.sent_by_tcu[-1].data[-1] == 0xCC  # the last consecutive frame, padded


def test_docs_have_the_did_table_and_every_dtc():
    from pathlib import Path

    from tcu.diag.dids import did_table_markdown
    from tcu.diag.dtc_memory import DTCS
    doc = (Path(__file__).resolve().parents[1] / "docs" / "diagnostics.md").read_text()
    assert did_table_markdown() in doc
    for d in DTCS:
        assert f"| {d.code} | 0x{d.number:06X} |" in doc, d.code
