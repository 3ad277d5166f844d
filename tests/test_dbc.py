"""The DBC is the interface contract (docs/message-set.md): names, layout, resolution, attributes."""
import warnings

import cantools
import pytest

from dbc import DBC_PATH, load_database, load_dbc
from dbc.e2e import data_id_of

CONTRACT = {
    "PLANT_Speeds": ("PLANT", 1, {"TurbineSpeed", "ClutchBSlip", "EngineSpeed"}),
    "PLANT_Powertrain": ("PLANT", 10, {"EngineTorque", "ThrottlePos", "OutputSpeed"}),
    "TCU_ValveCmd": ("TCU", 1, {"ValveB_Current", "ValveA_Current"}),
    # the driver node's (the plant process acting as the rest of the vehicle, docs/architecture.md)
    "DRIVER_Demand": ("PLANT", 10, {"AccelPedal", "BrakePressure", "Selector"}),
    "TCU_Status": ("TCU", 10, {"CurrentGear", "TargetGear", "ShiftPhase", "LoopOverruns",
                               "Fault_SpeedTimeout", "Fault_SpeedE2E", "Fault_ShiftAborted",
                               "ShiftInhibit", "Controller"}),
    "TCU_Debug": ("TCU", 1, {"SlipRef", "SlipError", "PressureB_Est", "PressureB_Des",
                             "IntegralState"}),
    # SimTime moved to PLANT_Time (PLANT_Truth is full); VehicleSpeed rides along with it.
    "PLANT_Truth": ("PLANT", 1, {"PressureB", "PressureA", "OutputTorque", "VehicleAccel",
                                 "ValvesDeenergized"}),
    "PLANT_Time": ("PLANT", 1, {"SimTime", "VehicleSpeed"}),
}
# the ISO-TP diagnostic channel: IDs fixed by the TCU's diagnostic addressing
DIAGNOSTIC = {"DIAG_FunctionalRequest": (0x7DF, "TESTER"), "DIAG_TCU_PhysRequest": (0x7E1, "TESTER"),
              "DIAG_TCU_Response": (0x7E9, "TCU")}
# XCP on CAN (tests/test_xcp_dbc.py checks them in every profile)
XCP = {"XCP_TCU_Command": (0x7F0, "XCP_MASTER"), "XCP_TCU_Response": (0x7F1, "TCU")}
PROTECTED = {"PLANT_Speeds", "TCU_ValveCmd", "PLANT_Powertrain", "DRIVER_Demand"}
# (max resolution per bit, range that must be representable)
RESOLUTION = {
    "rad/s": (0.05, None), "kPa": (1.0, None), "A": (0.0005, (0.0, 1.2)),
}
RANGES = {
    "TurbineSpeed": (-200, 1000), "ClutchBSlip": (-200, 1000), "EngineSpeed": (-200, 1000),
    "OutputSpeed": (-200, 1000), "EngineTorque": (-500, 1000), "ThrottlePos": (0, 100),
    "PressureB": (0, 2000), "PressureA": (0, 2000), "PressureB_Des": (0, 2000),
    "PressureB_Est": (0, 2000), "ValveB_Current": (0, 1.2), "ValveA_Current": (0, 1.2),
}


@pytest.fixture(scope="module")
def db():
    return load_database()


def test_loads_strict_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        db = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert {m.name for m in db.messages} == set(CONTRACT) | set(DIAGNOSTIC) | set(XCP)


def test_diagnostic_channel(db):
    from dbc.messages import diagnostic_ids, is_diagnostic
    for name, (frame_id, sender) in DIAGNOSTIC.items():
        m = db.get_message_by_name(name)
        assert (m.frame_id, m.senders, m.length, is_diagnostic(m)) == (frame_id, [sender], 8, True), name
    assert diagnostic_ids(db) == {0x7DF, 0x7E1, 0x7E9, 0x7F0, 0x7F1}  # ISO-TP and XCP: packets, not signals
    assert not any(is_diagnostic(db.get_message_by_name(n)) for n in CONTRACT)


def test_load_database_is_cached(db):
    assert load_database() is db


def test_contract_names_senders_periods(db):
    for name, (sender, period_ms, signals) in CONTRACT.items():
        m = db.get_message_by_name(name)
        assert m.senders == [sender], name
        assert m.cycle_time == period_ms, name
        assert signals <= {s.name for s in m.signals}, name


def test_classic_frames_11bit_little_endian(db):
    ids = [m.frame_id for m in db.messages]
    assert len(set(ids)) == len(ids)
    for m in db.messages:
        assert not m.is_extended_frame and m.frame_id < 0x800 and m.length <= 8, m.name
        assert not m.is_fd
        assert all(s.byte_order == "little_endian" for s in m.signals), m.name


def test_control_frames_win_arbitration(db):
    control = max(db.get_message_by_name(n).frame_id for n in
                  ("PLANT_Speeds", "TCU_ValveCmd", "PLANT_Powertrain", "DRIVER_Demand", "TCU_Status"))
    review = min(db.get_message_by_name(n).frame_id for n in
                 ("TCU_Debug", "PLANT_Truth", "PLANT_Time"))
    assert control < review


def test_every_message_and_signal_commented(db):
    for m in db.messages:
        assert m.comment, m.name
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name}"


def test_e2e_layout(db):
    for m in db.messages:
        data_id = data_id_of(m)
        assert (data_id is not None) == (m.name in PROTECTED), m.name
        if data_id is None:
            continue
        crc = m.get_signal_by_name(f"{m.name}_CRC")
        counter = m.get_signal_by_name(f"{m.name}_Counter")
        assert (crc.start, crc.length, crc.scale, crc.offset) == (0, 8, 1, 0)
        assert (counter.start, counter.length, counter.scale, counter.offset) == (8, 4, 1, 0)
        # no other signal may use bytes 0..1's CRC/counter bits
        for s in m.signals:
            if s not in (crc, counter):
                assert s.start >= 12, f"{m.name}.{s.name}"
    ids = [data_id_of(db.get_message_by_name(n)) for n in PROTECTED]
    assert len(set(ids)) == len(ids)


def test_resolution_and_ranges(db):
    for m in db.messages:
        for s in m.signals:
            if s.unit in RESOLUTION:
                assert s.scale <= RESOLUTION[s.unit][0] + 1e-12, f"{s.name}: {s.scale}"
            if s.name in RANGES:
                lo, hi = RANGES[s.name]
                assert s.minimum <= lo and s.maximum >= hi, s.name


def test_minimum_maximum_fit_raw_bits(db):
    """Clipping to [minimum, maximum] must give raw values that fit the signal's bits."""
    from dbc.messages import is_diagnostic
    for m in db.messages:
        if is_diagnostic(m):
            continue  # ISO-TP bytes, not a physical value
        for s in m.signals:
            raw_lo, raw_hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed \
                else (0, (1 << s.length) - 1)
            for phys in (s.minimum, s.maximum):
                raw = round((phys - s.offset) / s.scale)
                assert raw_lo <= raw <= raw_hi, f"{m.name}.{s.name} {phys}"


def test_simtime_covers_minutes_finely(db):
    s = db.get_message_by_name("PLANT_Time").get_signal_by_name("SimTime")
    assert s.length == 32 and s.scale <= 1e-4 and s.maximum >= 3600


def test_value_tables(db):
    status = db.get_message_by_name("TCU_Status")
    phases = set(map(str, status.get_signal_by_name("ShiftPhase").choices.values()))
    assert {"idle", "fill", "torque", "inertia", "lockup", "fault", "abort_ramp", "abort_return"} <= phases
    ctrl = set(map(str, status.get_signal_by_name("Controller").choices.values()))
    assert ctrl == {"sf", "ofb", "ofb_int"}


@pytest.mark.parametrize("profile", ["classic-1m", "classic-500k", "fd-secoc"])
def test_every_value_name_and_enum_value_fits_its_signal(profile):
    """A value table entry outside its signal's [minimum, maximum] cannot go on the wire: the
    codec clips it to the maximum, another name (ShiftReason held_lift_foot, 8, in a 3-bit
    signal went out as held_fault, 7). The TCU's enums for TCU_Status each have their name."""
    from dbc.messages import is_diagnostic
    from dbc.profiles import get_profile
    from tcu.phases import ShiftPhase, ShiftReason, ShiftType
    db = get_profile(profile).database()
    for m in db.messages:
        if is_diagnostic(m):
            continue
        for s in m.signals:
            for value, name in (s.choices or {}).items():
                assert s.minimum <= value <= s.maximum, f"{profile} {m.name}.{s.name} {name}={value}: " \
                                                        f"outside [{s.minimum}, {s.maximum}]"
    status = db.get_message_by_name("TCU_Status")
    for sig, enum in (("ShiftReason", ShiftReason), ("ShiftType", ShiftType), ("ShiftPhase", ShiftPhase)):
        choices = {v: str(n) for v, n in status.get_signal_by_name(sig).choices.items()}
        for e in enum:
            assert choices.get(int(e)) == e.name.lower(), f"{profile} TCU_Status.{sig}: {e.name}={int(e)}"


def test_load_dbc_errors_name_the_file(tmp_path):
    missing = tmp_path / "none.dbc"
    with pytest.raises(ValueError, match="none.dbc.*expected an existing file"):
        load_dbc(missing)
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a dbc\n")
    with pytest.raises(ValueError, match=r"bad.dbc: not a valid DBC") as info:
        load_dbc(bad)
    assert "\n" not in str(info.value)
