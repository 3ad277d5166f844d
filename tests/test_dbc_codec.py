"""Codec: round trip within resolution, E2E on encode/decode, robust decode, clipping."""
import can
import pytest
from hypothesis import given, settings, strategies as st

from dbc import load_database
from dbc.codec import Codec, Decoded, counter_signal, crc_signal
from dbc.e2e import E2EStatus
from dbc.messages import is_diagnostic

DB = load_database()
MESSAGES = [m.name for m in DB.messages if not is_diagnostic(m)]  # diagnostic frames carry ISO-TP bytes
PROTECTED = ["PLANT_Speeds", "TCU_ValveCmd", "PLANT_Powertrain"]


def user_signals(message):
    e2e = {crc_signal(message.name), counter_signal(message.name)}
    return [s for s in message.signals if s.name not in e2e]


def signal_values(message):
    """Hypothesis strategy for a physical-value dict inside every signal's DBC range."""
    fields = {}
    for s in user_signals(message):
        if s.choices or (s.scale == 1 and s.offset == 0):
            fields[s.name] = st.integers(int(s.minimum), int(s.maximum))
        else:
            fields[s.name] = st.floats(s.minimum, s.maximum, allow_nan=False)
    return st.fixed_dictionaries(fields)


def some_values(name):
    return {s.name: s.minimum for s in user_signals(DB.get_message_by_name(name))}


@pytest.mark.parametrize("name", MESSAGES)
def test_round_trip_within_resolution(name):
    message = DB.get_message_by_name(name)

    @settings(max_examples=150, deadline=None)
    @given(signal_values(message))
    def check(values):
        codec = Codec()
        data = codec.encode(name, values)
        assert len(data) == message.length
        out = codec.decode(message.frame_id, data, 0.0)
        assert out is not None and out.name == name and out.valid
        for s in user_signals(message):
            # tolerance: half a bit of quantization plus float noise
            assert out.signals[s.name] == pytest.approx(values[s.name], abs=s.scale / 2 + 1e-9), s.name
        assert codec.clipped_values == 0

    check()


def test_e2e_counter_and_crc_filled_by_encode():
    tx, rx = Codec(), Codec()
    for i in range(20):
        data = tx.encode("PLANT_Speeds", some_values("PLANT_Speeds"))
        out = rx.decode(0xA0, data, i * 0.001)
        assert out.e2e is E2EStatus.OK and out.signals["PLANT_Speeds_Counter"] == i % 16
    assert rx.monitors["PLANT_Speeds"].valid == 20


def test_caller_counter_is_ignored():
    codec = Codec()
    values = dict(some_values("TCU_ValveCmd"), TCU_ValveCmd_Counter=7, TCU_ValveCmd_CRC=1)
    assert codec.encode("TCU_ValveCmd", values)[1] & 0x0F == 0


@pytest.mark.parametrize("name", PROTECTED)
@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=12))
def test_random_payload_on_protected_id_never_raises(name, data):
    codec = Codec()
    out = codec.decode(DB.get_message_by_name(name).frame_id, data, 0.0)
    if len(data) != DB.get_message_by_name(name).length:
        assert out is None and codec.malformed_frames == 1
    else:
        assert isinstance(out, Decoded) and out.e2e in set(E2EStatus)


@pytest.mark.parametrize("name", PROTECTED)
@settings(max_examples=200, deadline=None)
@given(st.data())
def test_flipped_bit_detected_by_crc(name, data):
    message = DB.get_message_by_name(name)
    values = data.draw(signal_values(message))
    tx, rx = Codec(), Codec()
    frame = bytearray(tx.encode(name, values))
    bit = data.draw(st.integers(0, 8 * len(frame) - 1))
    frame[bit // 8] ^= 1 << (bit % 8)
    out = rx.decode(message.frame_id, bytes(frame), 0.0)
    assert out.e2e is E2EStatus.CRC_ERROR and not out.valid
    assert rx.monitors[name].crc_errors == 1


def test_unknown_and_malformed_counted():
    codec = Codec()
    assert codec.decode(0x7FF, bytes(8), 0.0) is None
    assert codec.decode(0xA0, bytes(7), 0.0) is None
    assert codec.decode(0x1A1, bytes(9), 0.0) is None
    assert (codec.unknown_frames, codec.malformed_frames) == (1, 2)
    ext = can.Message(arbitration_id=0xA0, data=bytes(8), is_extended_id=True)
    assert codec.decode_frame(ext, 0.0) is None and codec.unknown_frames == 2


def test_unprotected_message_has_no_verdict():
    codec = Codec()
    data = codec.encode("TCU_Status", some_values("TCU_Status"))
    out = codec.decode(0x1A1, data, 0.0)
    assert out.e2e is None and out.valid


def test_out_of_range_is_clipped_and_counted():
    codec = Codec()
    values = dict(some_values("TCU_ValveCmd"), ValveB_Current=5.0, ValveA_Current=-1.0)
    out = codec.decode(0xA1, codec.encode("TCU_ValveCmd", values), 0.0)
    assert out.signals["ValveB_Current"] == pytest.approx(1.2)
    assert out.signals["ValveA_Current"] == 0
    assert codec.clipped_values == 2 and codec.clipped_by_signal["ValveB_Current"] == 1


def test_choice_names_encode_and_decode():
    codec = Codec(decode_choices=True)
    values = dict(some_values("TCU_Status"), ShiftPhase="inertia", Controller="ofb_int")
    out = codec.decode(0x1A1, codec.encode("TCU_Status", values), 0.0)
    assert out.signals["ShiftPhase"] == "inertia" and out.signals["Controller"] == "ofb_int"
    assert Codec().decode(0x1A1, codec.encode("TCU_Status", values), 0.0).signals["ShiftPhase"] == 3


def test_encode_errors_name_the_item():
    codec = Codec()
    with pytest.raises(ValueError, match="message 'NoSuch': not in the DBC"):
        codec.encode("NoSuch", {})
    with pytest.raises(ValueError, match="PLANT_Speeds: signal EngineSpeed missing"):
        codec.encode("PLANT_Speeds", {"TurbineSpeed": 1, "ClutchBSlip": 1})
    with pytest.raises(ValueError, match="unknown signal 'Bogus'"):
        codec.encode("PLANT_Speeds", dict(some_values("PLANT_Speeds"), Bogus=1))
    with pytest.raises(ValueError, match="TurbineSpeed: expected a finite number, got nan"):
        codec.encode("PLANT_Speeds", dict(some_values("PLANT_Speeds"), TurbineSpeed=float("nan")))
    with pytest.raises(ValueError, match="ShiftPhase"):
        codec.encode("TCU_Status", dict(some_values("TCU_Status"), ShiftPhase="warp"))


def test_timeout_through_codec():
    codec = Codec(start_s=0.0)
    assert not codec.is_timed_out("PLANT_Speeds", 0.0035)
    assert codec.is_timed_out("PLANT_Speeds", 0.004)
    assert codec.counts()["e2e"]["PLANT_Speeds"]["timeouts"] == 1
    with pytest.raises(ValueError, match="TCU_Status: not E2E protected"):
        codec.is_timed_out("TCU_Status", 0.0)


def test_frame_is_classic_11bit():
    f = Codec().frame("PLANT_Speeds", some_values("PLANT_Speeds"))
    assert f.arbitration_id == 0xA0 and not f.is_extended_id and not f.is_fd and f.dlc == 8


def _every_message_of_every_profile():
    from dbc.profiles import get_profile, profile_names
    return [(p, m) for p in profile_names() for m in get_profile(p).database().messages
            if not is_diagnostic(m)]


@pytest.mark.parametrize("profile,message", _every_message_of_every_profile(),
                         ids=lambda x: x if isinstance(x, str) else x.name)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_the_fast_packer_gives_cantools_bytes(profile, message, data):
    """dbc.codec packs a payload with cantools' bit layout but its own scaling: the same bytes
    as Message.encode, for every message of every profile, over each signal's whole range,
    value names included (E2E and SecOC fields as raw numbers)."""
    from dbc.codec import _Packer
    packer = _Packer.of(message)
    assert packer is not None, f"{message.name}: no fast packer"
    values = {}
    for s in message.signals:
        lo, hi = (s.minimum, s.maximum) if s.minimum is not None and s.maximum is not None else (None, None)
        if lo is None:  # E2E / SecOC fields: the raw range
            raw = data.draw(st.integers(0, 2 ** s.length - 1))
            values[s.name] = raw * s.scale + s.offset
        elif s.choices and data.draw(st.booleans()):
            values[s.name] = str(data.draw(st.sampled_from(sorted(s.choices.values(), key=str))))
        elif s.is_float or not (s.scale == 1 and s.offset == 0):
            values[s.name] = data.draw(st.floats(lo, hi, allow_nan=False))
        else:
            values[s.name] = data.draw(st.integers(int(lo), int(hi)))
    want = message.encode(values, scaling=True, padding=False, strict=False)
    assert packer.pack(values) == want, values


@pytest.mark.parametrize("profile,message", _every_message_of_every_profile(),
                         ids=lambda x: x if isinstance(x, str) else x.name)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_the_fast_unpacker_gives_cantools_values(profile, message, data):
    """dbc.codec unpacks a little-endian integer message with shifts: the same values, of the
    same types, as Message.decode, for any payload, with and without value names."""
    from dbc.codec import _Packer
    packer = _Packer.of(message)
    assert packer is not None and packer.layout is not None, f"{message.name}: no fast unpacker"
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    for choices in (False, True):
        want = message.decode(payload, decode_choices=choices, scaling=True)
        got = packer.unpack(payload, choices)
        assert list(got) == list(want) and all(type(got[k]) is type(want[k]) and got[k] == want[k] for k in want), \
            (payload.hex(), got, want)
