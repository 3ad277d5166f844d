"""The driver's demand on the bus (DRIVER_Demand; in fd-secoc its signals ride in
PLANT_Powertrain): the message in every profile, the plant sending it as the rest of the
vehicle, the TCU taking it, and the TCU's reactions to a bad or missing one (the substitute:
pedal 0, gear held; TCU_Status flags; the DTCs over UDS). Frames fed by hand or through the
in-memory lockstep rig, time passed in; one lockstep run of the processes (`run --driver`)."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import can
import pytest
from cantools.autosar import compute_profile2_crc
from udsoncan import Response
from udsoncan.services import ReadDTCInformation

from dbc.e2e import data_id_of
from dbc.messages import DRIVER, POWERTRAIN, STATUS, VALVE_CMD, driver_message
from dbc.netns import netns_command, netns_unavailable_reason
from dbc.profiles import PROFILES, get_profile
from dbc.secoc import new_key, secoc_spec_of
from plant_emulator import Plant, load_scenario
from plant_emulator.plant_frames import PlantCanIO
from tcu.diag.dtc_memory import CDTC, PDTC, TFSLC
from tcu.phases import ShiftPhase, ShiftReason
from tcu.tcu_frames import TcuCanIO

from .uds_rig import Rig

T = 0.001
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
U0103, U0404 = 0xC10300, 0xC40400
DRIVER_SIGNALS = {"AccelPedal", "BrakePressure", "Selector"}


@pytest.fixture(scope="module")
def y_drive():
    """Plant outputs with a driver's demand unlike the defaults: 37.5 %, 12 bar, N."""
    y = Plant(load_scenario("nominal")).outputs()
    return dataclasses.replace(y, pedal_pct=37.5, brake_pressure_bar=12.0, selector=2.0)


def nodes(profile, driver=True):
    key = new_key() if get_profile(profile).secured else None
    db = get_profile(profile).database()
    tx = PlantCanIO(db=db, secoc_key=key, driver=driver, start_s=0.0)
    rx = TcuCanIO("ofb-int", db=db, secoc_key=key, driver=driver, start_s=0.0)
    return tx, rx


def feed_steps(tx, rx, y, k0, k1, drop=lambda f, k: False):
    """Steps k0..k1-1 of plant frames into the TCU's receive path; returns the last inputs."""
    for k in range(k0, k1):
        for f in tx.frames(y, k, False):
            if not drop(f, k):
                rx.receive(f, k * T)
    return rx.inputs((k1 - 1) * T, (k1 - 1) * T)


# --- the message set -----------------------------------------------------------------------
@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_driver_demand_in_every_profile(profile):
    db = get_profile(profile).database()
    m = db.get_message_by_name(driver_message(db))
    assert DRIVER_SIGNALS <= {s.name for s in m.signals}
    assert m.cycle_time == 10 and m.senders == ["PLANT"]
    assert data_id_of(m) is not None  # E2E in every profile
    assert (secoc_spec_of(m) is not None) == (profile == "fd-secoc")  # SecOC where the profile has it
    assert set(map(str, m.get_signal_by_name("Selector").choices.values())) == {"P", "R", "N", "D"}
    assert m.get_signal_by_name("AccelPedal").scale <= 0.1 and m.get_signal_by_name("AccelPedal").unit == "%"
    assert m.get_signal_by_name("BrakePressure").unit == "bar"
    # its own message where the profile can afford one (docs/message-set.md)
    assert m.name == (POWERTRAIN if profile == "fd-secoc" else DRIVER)
    ids = [data_id_of(x) for x in db.messages if data_id_of(x) is not None]
    assert len(ids) == len(set(ids))


# --- the plant sends it, the TCU takes it ------------------------------------------------------
def test_plant_sends_driver_demand_every_10_ms_only_as_the_driver_node(y_drive):
    tx, legacy = PlantCanIO(driver=True), PlantCanIO()
    sent = [[f.arbitration_id for f in tx.frames(y_drive, k, False)] for k in range(21)]
    did = tx.io.codec.frame_id(DRIVER)
    assert [k for k, ids in enumerate(sent) if did in ids] == [0, 10, 20]
    assert all(did not in [f.arbitration_id for f in legacy.frames(y_drive, k, False)] for k in range(21))
    f = next(f for f in tx.frames(y_drive, 30, False) if f.arbitration_id == did)
    sig = tx.io.codec.db.get_message_by_name(DRIVER).decode(bytes(f.data))
    assert (sig["AccelPedal"], sig["BrakePressure"], str(sig["Selector"])) == (37.5, 12.0, "N")


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_tcu_takes_the_driver_demand(profile, y_drive):
    tx, rx = nodes(profile)
    inp = feed_steps(tx, rx, y_drive, 0, 25)
    assert inp.driver_valid and (inp.pedal_pct, inp.brake_bar, inp.selector) == (37.5, 12.0, 2)
    assert rx.counters.received[driver_message(rx.io.codec.db)] == 3


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_a_bad_driver_frame_gives_the_substitute_until_a_good_one(profile, y_drive):
    tx, rx = nodes(profile)
    name = driver_message(rx.io.codec.db)
    did = rx.io.codec.frame_id(name)

    def corrupt(f):
        data = bytearray(f.data)
        data[2] ^= 0x01  # a payload bit: CRC (and in fd-secoc the MAC) no longer match
        return can.Message(arbitration_id=f.arbitration_id, data=bytes(data), is_fd=f.is_fd, is_extended_id=False)
    assert feed_steps(tx, rx, y_drive, 0, 10).driver_valid
    for f in tx.frames(y_drive, 10, False):
        rx.receive(corrupt(f) if f.arbitration_id == did else f, 10 * T)
    inp = rx.inputs(10 * T, 10 * T)
    assert not inp.driver_valid
    assert rx.counters.e2e_rejected[name] + rx.counters.secoc_rejected[name] == 1
    st = rx.status_signals(_outputs(), 10 * T)
    assert st["Fault_DriverE2E"] == 1 and st["Fault_DriverTimeout"] == 0
    # the substitute until the receive path accepts a frame of it again (the classic profiles:
    # the next; fd-secoc: the one after, the next being an E2E counter jump of 2 after the MAC
    # failure took the corrupted one before its E2E check)
    back = None
    for k in range(11, 41):
        accepted = [rx.receive(f, k * T) == name for f in tx.frames(y_drive, k, False) if f.arbitration_id == did]
        valid = rx.inputs(k * T, k * T).driver_valid
        if back is None:
            assert valid == any(accepted), k
            back = k if valid else None
        else:
            assert valid, k
    assert back == (30 if profile == "fd-secoc" else 20)


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_driver_frame_timeout(profile, y_drive):
    tx, rx = nodes(profile)
    name = driver_message(rx.io.codec.db)
    did = rx.io.codec.frame_id(name)
    feed_steps(tx, rx, y_drive, 0, 11)  # frames of steps 0 and 10
    gone = lambda f, k: f.arbitration_id == did  # noqa: E731
    # 3 periods of 10 ms plus the sampling tolerance after the last frame (dbc/e2e.py)
    valid = [feed_steps(tx, rx, y_drive, k, k + 1, gone).driver_valid for k in range(11, 60)]
    first_bad = 11 + valid.index(False)
    assert 40 <= first_bad <= 46 and not any(valid[first_bad - 11:])
    assert rx.faults(59 * T)["driver_timeout"]
    assert rx.status_signals(_outputs(), 59 * T)["Fault_DriverTimeout"] == 1


def test_selector_outside_its_table_is_a_bad_frame(y_drive):
    tx, rx = nodes("classic-1m")
    m = rx.io.codec.db.get_message_by_name(DRIVER)
    feed_steps(tx, rx, y_drive, 0, 10)
    f = next(f for f in tx.frames(y_drive, 10, False) if f.arbitration_id == m.frame_id)
    data = bytearray(f.data)
    data[1] = (data[1] & 0x0F) | (7 << 4)  # Selector 7: no P/R/N/D
    data[0] = compute_profile2_crc(bytes(data), data_id_of(m))
    rx.receive(can.Message(arbitration_id=m.frame_id, data=bytes(data), is_extended_id=False), 10 * T)
    assert not rx.inputs(10 * T, 10 * T).driver_valid
    assert rx.counters.out_of_range[DRIVER] == 1 and rx.counters.e2e_rejected[DRIVER] == 0


def test_a_tcu_without_the_driver_frame_uses_the_throttle_and_reports_no_schedule(y_drive):
    tx, rx = PlantCanIO(driver=True, start_s=0.0), TcuCanIO("ofb-int", start_s=0.0)
    inp = feed_steps(tx, rx, y_drive, 0, 25)
    assert inp.driver_valid and inp.pedal_pct == inp.throttle_pct and inp.selector == 3
    assert DRIVER not in rx.counters.received
    st = rx.status_signals(_outputs(requested_gear=2, shift_type=1, shift_reason=1), 0.0)
    assert (st["RequestedGear"], st["ShiftType"], st["ShiftReason"], st["Fault_DriverTimeout"]) == (0, 0, 0, 0)
    _, rx2 = nodes("classic-1m")
    st = rx2.status_signals(_outputs(requested_gear=2, shift_type=1, shift_reason=1), 0.0)
    assert (st["RequestedGear"], st["ShiftType"], st["ShiftReason"]) == (2, 1, 1)


def _outputs(**kw):
    from tcu.logic import TcuOutputs
    return TcuOutputs(1.0, 0.0, 1, 1, ShiftPhase.IDLE, 0, 0, 0, 0, 0, False, False, False, **kw)


# --- the TCU node in the lockstep rig ------------------------------------------------------------
def _run_rig(driver, until_s=4.0, drop=None):
    rig = Rig(driver=driver, diagnostics=True)
    rig.drop = drop
    cmds, status = [], []
    vid, sid = rig.pio.io.codec.frame_id(VALVE_CMD), rig.pio.io.codec.frame_id(STATUS)
    db = rig.pio.io.codec.db
    orig = rig.pio.receive

    def spy(f, now):
        if f.arbitration_id == vid:
            cmds.append(bytes(f.data))
        elif f.arbitration_id == sid:
            status.append(db.get_message_by_name(STATUS).decode(bytes(f.data), decode_choices=False))
        return orig(f, now)
    rig.pio.receive = spy
    rig.run_until(until_s)
    return rig, cmds, status


def test_the_driver_frame_carrying_the_throttle_changes_no_command():
    """The single-shift run with the driver's frame (the scenario's throttle as the pedal):
    every TCU_ValveCmd byte for byte as without it, through the shift; TCU_Status now names it."""
    _, legacy, st0 = _run_rig(False, 6.0)
    rig, cmds, st = _run_rig(True, 6.0)
    assert len(cmds) == len(legacy) > 3000 and cmds == legacy  # the run ends 0.3 s after lock-up
    assert {s["RequestedGear"] for s in st0} == {0}
    shifting = [s for s in st if s["ShiftPhase"] not in (0,)]
    assert shifting and {(s["ShiftType"], s["ShiftReason"], s["RequestedGear"]) for s in shifting} == {(1, 1, 2)}
    assert st[-1]["CurrentGear"] == 2 and st[-1]["ShiftPhase"] == 0


def test_driver_timeout_holds_the_gear_and_sets_a_dtc_read_over_uds():
    """stop:DRIVER_Demand from 0.5 s: the upshift (due at 2.62 s) never starts; U0103 confirmed;
    TCU_Status flags it, ShiftReason held_fault. The frames back at 4 s: the shift runs."""
    rig = Rig(driver=True, max_duration_s=8.0)
    did = rig.pio.io.codec.frame_id(DRIVER)
    rig.drop = lambda f, k: f.arbitration_id == did and 500 <= k < 4000
    sid = rig.pio.io.codec.frame_id(STATUS)
    smsg = rig.pio.io.codec.db.get_message_by_name(STATUS)
    status = []
    orig = rig.pio.receive
    rig.pio.receive = lambda f, now: (status.append((now, smsg.decode(bytes(f.data), decode_choices=False)))
                                      if f.arbitration_id == sid else None, orig(f, now))[1]
    rig.run_until(3.9)
    held = [s for t, s in status if 0.6 <= t <= 3.9]
    assert held and all(s["ShiftPhase"] == 0 and s["CurrentGear"] == 1 for s in held)
    assert all(s["Fault_DriverTimeout"] == 1 and s["ShiftReason"] == int(ShiftReason.HELD_FAULT)
               and s["ShiftInhibit"] == 1 for s in held)
    resp = Response.from_payload(rig.request(b"\x19\x02\x2F"))
    ReadDTCInformation.interpret_response(resp, subfunction=2)
    found = {d.id: d.status.get_byte_as_int() for d in resp.service_data.dtcs}
    assert U0103 in found and found[U0103] & (TFSLC | PDTC | CDTC) == TFSLC | PDTC | CDTC, found
    rig.run_until(5.0)
    assert any(s["ShiftPhase"] != 0 for t, s in status if t > 4.0)  # frames back: the upshift


needs_netns = pytest.mark.skipif(netns_unavailable_reason() is not None,
                                 reason=f"needs a private network namespace: {netns_unavailable_reason()}")


@needs_netns
def test_lockstep_run_with_the_driver_frame_sends_the_golden_commands(tmp_path):
    """`tcu-hil run --driver` (the plant process as the driver node): the TCU_ValveCmd and
    PLANT_Speeds payloads of the golden lockstep trace (tests/data), one frame for one; the
    DRIVER_Demand frames every 10 ms besides."""
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "lockstep", "--scenario", "nominal",
            "--controller", "ofb-int", "--after-shift", "0.3", "--out", str(tmp_path), "--no-netns", "--no-plots",
            "--driver"]
    done = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert done.returncode == 0, done.stdout + done.stderr

    from tests.test_golden import per_message as per_id
    db = get_profile("classic-1m").database()
    golden = per_id(can.LogReader(str(DATA / "golden_lockstep.log.gz")))
    new = per_id(can.LogReader(str(tmp_path / "trace.log")))
    for name in (VALVE_CMD, "PLANT_Speeds"):
        fid = db.get_message_by_name(name).frame_id
        assert new[fid] == golden[fid], name
    n_driver = len(new[db.get_message_by_name(DRIVER).frame_id])
    assert abs(n_driver - len(golden[db.get_message_by_name(POWERTRAIN).frame_id])) <= 1


@needs_netns
def test_lockstep_run_driver_frame_stopped_on_the_wire_then_replayed(tmp_path):
    """`run --driver --fault stop:DRIVER_Demand@1s+2s`: the plant's fault bus keeps the frame
    off the wire; the TCU holds 1st past the upshift (2.62 s undisturbed) until the frames come
    back at 3 s, flags it in TCU_Status and stores U0103; `tcu-hil replay` of the trace gives
    the recorded commands bit for bit (the replayed TCU takes the driver's demand, as the run's
    did: its TCU_Status carried RequestedGear)."""
    from hil_scripts.results.replay_report import run_replay
    import json
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "lockstep", "--scenario", "nominal",
            "--controller", "ofb-int", "--after-shift", "0.3", "--out", str(out), "--no-netns", "--no-plots",
            "--driver", "--fault", "stop:DRIVER_Demand@1s+2s"]
    done = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert done.returncode == 0, done.stdout + done.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["shift_completed"] and 3.0 <= s["shifts"][0]["shift_start_s"] <= 3.05, s["shifts"][0]
    db = get_profile("classic-1m").database()
    st = db.get_message_by_name(STATUS)
    flags = [(m.timestamp, st.decode(bytes(m.data), decode_choices=False))
             for m in can.LogReader(str(out / "trace.log")) if m.arbitration_id == st.frame_id]
    timed_out = [t for t, d in flags if d["Fault_DriverTimeout"]]
    assert timed_out and 1.0 < min(timed_out) <= 1.05 and 3.0 <= max(timed_out) <= 3.05
    assert all(d["ShiftPhase"] == 0 and d["CurrentGear"] == 1 for t, d in flags if 1.05 <= t <= 3.0)
    mem = json.loads((out / "dtc_memory.json").read_text())
    assert mem["dtcs"]["U0103"]["status"] & CDTC
    rep = run_replay(out / "trace.log", tmp_path / "replay", plots=False)
    assert rep["identical"] and rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"] > 3000
