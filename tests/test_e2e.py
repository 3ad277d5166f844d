"""E2E profile 2: protector and monitor policy (dbc/e2e.py docstring)."""
import pytest
from cantools.autosar import check_profile2_crc, compute_profile2_crc

from dbc import load_database
from dbc.e2e import E2EMonitor, E2EProtector, E2EStatus, data_id_of, profile2_crc
from hypothesis import given, settings, strategies as st

DATA_ID = 0x1A
T = 0.001  # 1 ms cycle


def frames(n, start=0):
    p = E2EProtector(DATA_ID, counter=start)
    return [p.protect(bytes([0, 0, i & 0xFF, 3, 4, 5, 6, 7])) for i in range(n)]


def test_protector_matches_cantools_and_wraps():
    out = frames(20)
    assert [f[1] & 0x0F for f in out] == [i % 16 for i in range(20)]
    for f in out:
        assert f[0] == compute_profile2_crc(f, DATA_ID)
        assert check_profile2_crc(f, DATA_ID)


@settings(max_examples=300)
@given(st.binary(min_size=2, max_size=64), st.integers(0, 255))
def test_table_crc_is_cantools_crc(payload, data_id):
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


def test_table_crc_every_data_id_and_byte():
    for data_id in range(256):
        for b in (0x00, 0x2F, 0x80, 0xFF, data_id):
            p = bytes([0, b, 0x55, b ^ 0xAA])
            assert profile2_crc(p, data_id) == compute_profile2_crc(p, data_id), (data_id, b)


def test_protector_keeps_high_nibble_and_rejects_short():
    p = E2EProtector(DATA_ID, counter=5)
    assert p.protect(bytes([0, 0xA0, 1]))[1] == 0xA5
    with pytest.raises(ValueError, match="at least 2 bytes"):
        p.protect(b"\x00")
    with pytest.raises(ValueError, match="data ID"):
        E2EProtector(256)


def test_in_sequence_frames_are_valid():
    m = E2EMonitor(DATA_ID, T)
    assert all(m.check(f, i * T) is E2EStatus.OK for i, f in enumerate(frames(40)))
    assert (m.received, m.valid, m.crc_errors, m.counter_errors, m.timeouts) == (40, 40, 0, 0, 0)


def test_bad_crc_dropped_next_frame_still_valid():
    fs = frames(4)
    bad = bytearray(fs[1]); bad[3] ^= 0x01
    m = E2EMonitor(DATA_ID, T)
    got = [m.check(f, i * T) for i, f in enumerate([fs[0], bytes(bad), fs[2], fs[3]])]
    assert got == [E2EStatus.OK, E2EStatus.CRC_ERROR, E2EStatus.OK, E2EStatus.OK]
    assert (m.crc_errors, m.counter_errors, m.valid) == (1, 0, 3)


def test_wrong_data_id_is_a_crc_error():
    m = E2EMonitor(DATA_ID + 1, T)
    assert m.check(frames(1)[0], 0.0) is E2EStatus.CRC_ERROR


def test_counter_jump_dropped_then_resync():
    fs = frames(6)
    m = E2EMonitor(DATA_ID, T)
    got = [m.check(f, i * T) for i, f in enumerate([fs[0], fs[2], fs[3], fs[4]])]
    assert got == [E2EStatus.OK, E2EStatus.COUNTER_ERROR, E2EStatus.OK, E2EStatus.OK]
    assert m.counter_errors == 1


def test_repeated_frame_is_a_counter_error():
    fs = frames(3)
    m = E2EMonitor(DATA_ID, T)
    got = [m.check(f, i * T) for i, f in enumerate([fs[0], fs[1], fs[1], fs[2]])]
    assert got == [E2EStatus.OK, E2EStatus.OK, E2EStatus.COUNTER_ERROR, E2EStatus.OK]


def test_first_frame_accepted_with_any_counter():
    m = E2EMonitor(DATA_ID, T)
    assert m.check(frames(1, start=9)[0], 0.0) is E2EStatus.OK


def test_timeout_after_n_periods_counted_once():
    m = E2EMonitor(DATA_ID, T, timeout_periods=3)
    fs = frames(3)
    assert m.check(fs[0], 0.010) is E2EStatus.OK
    assert not m.is_timed_out(0.013)          # exactly 3 periods: still in time
    assert not m.is_timed_out(0.0135)         # ... and within the receiver's half-period tolerance
    assert m.is_timed_out(0.01351)            # more than 3.5 periods: timed out (a 4th look sees it)
    assert m.is_timed_out(0.020) and m.timeouts == 1
    assert m.check(fs[1], 0.021) is E2EStatus.OK
    assert not m.is_timed_out(0.021) and m.timeouts == 1


def test_timeout_detected_by_late_frame_without_polling():
    m = E2EMonitor(DATA_ID, T)
    fs = frames(2)
    m.check(fs[0], 0.0)
    m.check(fs[1], 0.5)
    assert m.timeouts == 1 and not m.is_timed_out(0.5)


def test_invalid_frames_do_not_refresh_deadline():
    m = E2EMonitor(DATA_ID, T)
    fs = frames(1)
    m.check(fs[0], 0.0)
    bad = bytearray(fs[0]); bad[0] ^= 0xFF
    for k in range(1, 6):
        m.check(bytes(bad), k * T)
    assert m.is_timed_out(5 * T) and m.crc_errors == 5


def test_start_time_and_no_data():
    assert E2EMonitor(DATA_ID, T).is_timed_out(0.0)   # no data, no start: not usable
    m = E2EMonitor(DATA_ID, T, start_s=1.0)
    assert not m.is_timed_out(1.003) and m.is_timed_out(1.004) and m.timeouts == 1


def test_for_message_reads_dbc():
    db = load_database()
    msg = db.get_message_by_name("PLANT_Speeds")
    m = E2EMonitor.for_message(msg)
    assert m.data_id == data_id_of(msg) and m.cycle_time_s == pytest.approx(0.001)
    assert m.timeout_s == pytest.approx(0.003)
    with pytest.raises(ValueError, match="TCU_Status: not E2E protected"):
        E2EMonitor.for_message(db.get_message_by_name("TCU_Status"))


def test_bad_parameters():
    with pytest.raises(ValueError, match="cycle time"):
        E2EMonitor(DATA_ID, 0)
    with pytest.raises(ValueError, match="timeout_periods"):
        E2EMonitor(DATA_ID, T, timeout_periods=0)
