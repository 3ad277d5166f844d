"""Fault injection: the SPEC parser (one-line errors), the wire faults of FaultBus by hand, and
the fault matrix end to end (`tcu-hil run --fault ...` in a private network namespace), each
fault checked from the trace against its written reaction (hil_scripts.faults.grammar.REACTIONS,
docs/faults.md): detection time, flag, safe state, recovery. Lockstep runs, short
(--after-shift 0.1); the kills are realtime (lockstep has no clock without the peer).
Timing is simulated time from the trace, never wall-clock time. The fault times are placed
in the shift's phases as the offline run of the shipped calibration has them (lockstep
reproduces it), not written in by hand.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from dbc import load_database
from dbc.codec import Codec
from dbc.netns import netns_command, netns_unavailable_reason
from hil_scripts.sim.closed_loop import simulate
from hil_scripts.nodes.faultbus import FaultBus
from hil_scripts.faults.grammar import check_kills, parse_fault, parse_kill
from hil_scripts.trace.faults_seen import faults_seen
from hil_scripts.results.metrics import summarize
from plant_emulator import load_scenario
from tcu.calibration import load_calibration
from tests.realtime import host_disturbance, retry
from tests.test_hil_run import node_record, per_message

ROOT = Path(__file__).resolve().parents[1]
needs_netns = pytest.mark.skipif(netns_unavailable_reason() is not None,
                                 reason=f"needs a private network namespace: {netns_unavailable_reason()}")
DB = load_database()
ID = {m.name: m.frame_id for m in DB.messages}
# Where the nominal / ofb-int shift is (lockstep reproduces the offline run): fault times
# inside its fill phase (0.15 s long) and inertia phase (~0.4 s), in ms steps.
_SHIFT = summarize(simulate(load_scenario("nominal"), load_calibration(), "ofb-int"))["shifts"][0]
FILL = round(_SHIFT["shift_start_s"] + 0.08, 3)
INERTIA = round(_SHIFT["inertia_start_s"] + 0.06, 3)
LOCKUP = _SHIFT["lockup_s"]
assert _SHIFT["shift_start_s"] < FILL < _SHIFT["inertia_start_s"] < INERTIA < LOCKUP - 0.25


# --- parser -------------------------------------------------------------------------------
@pytest.mark.parametrize("text, check", [
    ("drop:PLANT_Speeds:0.05", lambda s: s.probability == 0.05 and s.start_s is None and s.sender == "PLANT"),
    ("delay:TCU_ValveCmd:3ms", lambda s: abs(s.delay_s - 0.003) < 1e-12 and s.sender == "TCU"),
    ("corrupt-crc:PLANT_Speeds:0.01", lambda s: s.probability == 0.01),
    ("freeze-counter:TCU_ValveCmd@2.9s", lambda s: s.start_s == 2.9 and s.duration_s is None),
    ("stop:PLANT_Speeds@2.95s+50ms", lambda s: s.start_s == 2.95 and abs(s.duration_s - 0.05) < 1e-12),
    ("flood:0x000:1000/s", lambda s: s.frame_id == 0 and s.rate_per_s == 1000 and s.sender == "INJECTOR"),
    ("nan:PLANT_Speeds.TurbineSpeed@3.0s", lambda s: s.signal == "TurbineSpeed" and s.one_shot),
    ("dlc:PLANT_Speeds:4@3.0s", lambda s: s.dlc == 4 and s.one_shot),
    ("unknown-id:0x7FF:100/s", lambda s: s.frame_id == 0x7FF),
    ("spoof:TCU_ValveCmd@2.9s+100ms", lambda s: s.rate_per_s == 200 and s.message == "TCU_ValveCmd"),
    ("spoof:TCU_ValveCmd:50/s", lambda s: s.rate_per_s == 50),
    ("stop:PLANT_Speeds@2950ms", lambda s: abs(s.start_s - 2.95) < 1e-12),
    ("withhold:TCU_ValveCmd:2ms@2.83s", lambda s: abs(s.delay_s - 0.002) < 1e-12 and s.one_shot and s.sender == "TCU"),
    ("withhold:PLANT_Speeds:20ms@2.95s+50ms", lambda s: not s.one_shot and s.sender == "PLANT"),
    ("resync:PLANT_Speeds:150ms@3.05s+0.18s", lambda s: abs(s.delay_s - 0.15) < 1e-12 and s.duration_s == 0.18),
    ("replay:TCU_ValveCmd:20ms@2.8s+50ms", lambda s: abs(s.delay_s - 0.02) < 1e-12 and s.rate_per_s is None),
    ("replay:TCU_ValveCmd:100/s", lambda s: s.rate_per_s == 100 and s.delay_s is None),
])
def test_parse_good(text, check):
    assert check(parse_fault(text))


@pytest.mark.parametrize("text, words", [
    ("", ["expected", "empty"]),
    ("dorp:PLANT_Speeds:0.1", ["'dorp:PLANT_Speeds:0.1'", "fault kind", "'dorp'"]),
    ("drop:PLANT_Sped:0.1", ["DBC message name", "'PLANT_Sped'"]),
    ("drop:PLANT_Speeds:1.5", ["probability", "'1.5'"]),
    ("drop:PLANT_Speeds", ["drop:MSG:P", "0 parameter"]),
    ("delay:TCU_ValveCmd:3xs", ["delay", "'3xs'"]),
    ("stop:PLANT_Speeds", ["start time", "no '@T'"]),
    ("stop:PLANT_Speeds@abc", ["start time", "'abc'"]),
    ("stop:PLANT_Speeds@1s+0ms", ["duration > 0"]),
    ("corrupt-crc:PLANT_Truth:0.1", ["E2E-protected", "PLANT_Truth (not protected)"]),
    ("flood:0x800:100/s", ["11-bit CAN ID", "0x800"]),
    ("flood:0x000:fast", ["rate like 1000/s", "'fast'"]),
    ("unknown-id:0x0A0:100/s", ["not in the DBC", "PLANT_Speeds"]),
    ("nan:PLANT_Speeds.Turbine@1s", ["signal of PLANT_Speeds", "'Turbine'"]),
    ("nan:PLANT_Speeds@1s", ["MSG.SIGNAL"]),
    ("nan:TCU_Status.Fault_SpeedE2E@1s", ["outside its DBC range"]),
    ("dlc:PLANT_Speeds:8@1s", ["DLC 0..8 other than PLANT_Speeds's 8", "'8'"]),
    ("withhold:TCU_ValveCmd@1s", ["withhold:MSG:LAG", "0 parameter"]),
    ("withhold:PLANT_Truth:2ms", ["E2E-protected", "PLANT_Truth (not protected)"]),
    ("resync:PLANT_Speeds:2s@1s", ["lag 0 < LAG <= 1 s", "'2s'"]),
    ("replay:TCU_ValveCmd:soon", ["rate like 200/s or a lag like 20ms", "'soon'"]),
])
def test_parse_bad_one_line(text, words):
    with pytest.raises(ValueError) as e:
        parse_fault(text)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("--fault")
    for w in words:
        assert w in msg, (w, msg)


def test_lockstep_markers_and_kills_restricted():
    with pytest.raises(ValueError, match="PLANT_Time and TCU_Debug in lockstep"):
        parse_fault("stop:TCU_Debug@1s", "lockstep")
    parse_fault("stop:TCU_Debug@1s", "realtime")
    # the attacker's withholding of the profile's lockstep step marker would stall the plant
    with pytest.raises(ValueError, match="other than TCU_ValveCmd in lockstep of bus profile fd-secoc"):
        parse_fault("withhold:TCU_ValveCmd:2ms@1s", "lockstep", "fd-secoc")
    parse_fault("withhold:TCU_ValveCmd:2ms@1s", "realtime", "fd-secoc")
    parse_fault("resync:PLANT_Speeds:150ms@1s+0.2s", "lockstep", "fd-secoc")
    with pytest.raises(ValueError, match="--mode realtime"):
        check_kills([parse_kill("tcu@3s")], "lockstep")
    with pytest.raises(ValueError, match="--kill plant@T"):
        check_kills([parse_kill("plant@3s", "restart")], "realtime")
    with pytest.raises(ValueError, match="NODE tcu or plant"):
        parse_kill("gearbox@3s")


def reaction_rows() -> dict[str, list[str]]:
    """The reaction table of docs/faults.md (its only copy): fault kind -> its cells."""
    doc = (ROOT / "docs" / "faults.md").read_text()
    table = doc.split("## Expected reactions", 1)[1].split("\n## ", 1)[0]
    rows: dict[str, list[str]] = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        m = re.match(r"`([a-z-]+)", cells[0]) if line.startswith("| `") else None
        if m:
            kind = re.search(r"\(`(kill-[a-z]+)`\)", cells[0])
            rows.setdefault(kind.group(1) if kind else m.group(1), []).append(cells)
    return rows


def test_reaction_table_has_a_full_row_for_every_kind():
    from hil_scripts.faults.grammar import KINDS
    rows = reaction_rows()
    assert set(rows) == set(KINDS) | {"kill-tcu", "kill-plant"}
    for kind, cells_list in rows.items():
        for cells in cells_list:
            assert len(cells) == 6 and all(cells[3:]), (kind, cells)  # detected within, flag, normal again


def test_cli_bad_spec_is_one_line():
    done = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "run", "--fault", "drop:PLANT_Speeds:2",
                           "--no-netns", "--out", "/nonexistent/x"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "drop:PLANT_Speeds:2" in lines[0] and "probability" in lines[0], done.stderr


# --- FaultBus by hand ----------------------------------------------------------------------
class _Sink:
    def __init__(self):
        self.sent = []

    def send(self, m, timeout=None):
        self.sent.append(m)

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass


def _plant_frames(codec: Codec, step: int):
    return [codec.frame("PLANT_Time", {"SimTime": step * 1e-3, "VehicleSpeed": 1.0}),
            codec.frame("PLANT_Speeds", {"TurbineSpeed": 300.0, "ClutchBSlip": 100.0, "EngineSpeed": 310.0})]


def _drive(specs, n=40, seed=0):
    sink = _Sink()
    bus = FaultBus(sink, [parse_fault(s) for s in specs], "PLANT", seed)
    codec = Codec()
    for k in range(n):
        for f in _plant_frames(codec, k):
            bus.send(f)
    return [m for m in sink.sent if m.arbitration_id == ID["PLANT_Speeds"]], bus


def _judge(frames):
    rx = Codec(start_s=0.0)
    return [rx.decode_frame(f, i * 1e-3) for i, f in enumerate(frames)]


def test_faultbus_stop_window_and_wire_count():
    sp, bus = _drive(["stop:PLANT_Speeds@0.010s+5ms"])
    assert len(sp) == 35
    assert isinstance(bus, can.BusABC)  # a python-can bus wrapping the node's own
    rep = bus.injection_report()
    assert rep["faults"] == [{"fault": "stop:PLANT_Speeds@0.010s+5ms", "injected": 5, "first_injected_s": 0.01}]
    assert rep["on_wire"]["PLANT_Speeds"] == 35 and rep["on_wire"]["PLANT_Time"] == 40


def test_faultbus_drop_is_seeded():
    a, _ = _drive(["drop:PLANT_Speeds:0.3"], seed=1)
    b, _ = _drive(["drop:PLANT_Speeds:0.3"], seed=1)
    c, _ = _drive(["drop:PLANT_Speeds:0.3"], seed=2)
    assert [bytes(m.data) for m in a] == [bytes(m.data) for m in b]
    assert [bytes(m.data) for m in a] != [bytes(m.data) for m in c]


def test_faultbus_corrupt_freeze_nan_dlc():
    sp, _ = _drive(["corrupt-crc:PLANT_Speeds:1@0.005s+2ms"])
    d = [Codec().decode_frame(f, 0.0) for f in sp[5:7]]
    assert all(x is not None and x.e2e.value == "crc_error" for x in d)
    sp, _ = _drive(["freeze-counter:PLANT_Speeds@0.010s"])
    assert len({m.data[1] & 15 for m in sp[10:]}) == 1
    v = _judge(sp)
    assert all(x.valid for x in v[:11]) and not any(x.valid for x in v[11:])
    sp, _ = _drive(["nan:PLANT_Speeds.TurbineSpeed@0.020s"])
    v = _judge(sp)
    assert all(x.valid for x in v)  # E2E intact ...
    assert v[20].signals["TurbineSpeed"] > 1000 and v[21].signals["TurbineSpeed"] == pytest.approx(300, abs=0.05)
    sp, _ = _drive(["dlc:PLANT_Speeds:4@0.020s"])
    assert [len(m.data) for m in sp].count(4) == 1 and len(sp[20].data) == 4


def test_faultbus_delay_fifo_keeps_order():
    sp, _ = _drive(["delay:PLANT_Speeds:3ms@0.010s+10ms"])
    counters = [m.data[1] & 15 for m in sp]
    assert len(sp) == 40 and counters == [k % 16 for k in range(40)]
    assert all(x.valid for x in _judge(sp))  # order and counter sequence intact


K0 = 2000  # steps: well after the start (a SimTime near 0 is a restarted plant's)


def _drive_secoc(specs, n=60, k0=K0):
    """The plant's frames of fd-secoc (SimTime in PLANT_Truth, then PLANT_Speeds) through its
    fault bus, steps k0.. k0+n-1; what went on the wire."""
    from dbc.profiles import get_profile
    from dbc.secoc import new_key
    db = get_profile("fd-secoc").database()
    sink = _Sink()
    bus = FaultBus(sink, [parse_fault(s) for s in specs], "PLANT", 0, db)
    codec = Codec(db, secoc_key=new_key())
    bus.went_out = []  # per step: whether its own PLANT_Speeds went on the wire when it was sent
    for k in range(k0, k0 + n):
        bus.send(codec.frame("PLANT_Truth", {"SimTime": k * 1e-3, "VehicleSpeed": 1.0, "PressureB": 0.0,
                                             "PressureA": 0.0, "OutputTorque": 0.0, "VehicleAccel": 0.0,
                                             "ValvesDeenergized": 0, "CommandSecOCFailed": 0}))
        bus.send(codec.frame("PLANT_Speeds", {"TurbineSpeed": 300.0, "ClutchBSlip": 100.0, "EngineSpeed": 310.0},
                             k))
        bus.went_out.append(bus.last_frame_on_wire(db.get_message_by_name("PLANT_Speeds").frame_id))
    return sink.sent, bus, db


def test_faultbus_secoc_withhold_and_resync():
    sent, bus, db = _drive_secoc(["withhold:PLANT_Speeds:2ms@2.010s", "withhold:PLANT_Speeds:20ms@2.020s+5ms"])
    sid, tid = db.get_message_by_name("PLANT_Speeds").frame_id, db.get_message_by_name("PLANT_Truth").frame_id
    steps = [(m.data[8] - K0) % 256 for m in sent if m.arbitration_id == sid]  # the freshness bits: the step
    # one frame withheld and sent 2 ms later, before that step's own; 5 withheld 20 ms
    assert steps[:13] == list(range(10)) + [11, 10, 12]
    i = steps.index(19)
    assert steps[i + 1] == 25 and steps[i + 16:i + 26] == [20, 40, 21, 41, 22, 42, 23, 43, 24, 44]
    # the lockstep plant waits for the TCU only on a step whose own frame went out when due
    assert [k for k, went in enumerate(bus.went_out) if not went] == [10, 20, 21, 22, 23, 24]
    rep = bus.injection_report()
    assert [f["sent_late"] for f in rep["faults"]] == [1, 5] and rep["on_wire"]["PLANT_Speeds"] == 60
    # resync: before each withheld frame the 3 frames last sent on time again, then PLANT_Truth
    # with SimTime set to the withheld frame's step (the hint), then the frame
    sent, bus, db = _drive_secoc(["resync:PLANT_Speeds:20ms@2.010s+25ms"])
    i = next(j for j, m in enumerate(sent) if m.arbitration_id == sid and (m.data[8] - K0) % 256 == 10)
    burst = sent[i - 4:i + 1]
    assert [(m.data[8] - K0) % 256 for m in burst[:3]] == [7, 8, 9] and burst[3].arbitration_id == tid
    assert db.get_message_by_name("PLANT_Truth").decode(bytes(burst[3].data))["SimTime"] == pytest.approx(2.010)
    assert sent[i - 5].arbitration_id == tid and sent[i - 5].data != burst[3].data  # the genuine time of step 30
    assert bus.injection_report()["faults"][0]["sent_late"] == 25 * 5


def test_spoofed_earlier_simtime_moves_neither_the_recorder_clock_nor_the_review_rows():
    """SimTime is not authenticated: resync's hint (an earlier SimTime in one frame) must not
    move the lockstep trace's time back, nor the review's rows; a plant that restarts (SimTime
    back near 0) and a second recording (SimTime that stays back) still do."""
    from hil_scripts.nodes.recorder import VirtualClock
    from hil_scripts.trace.decode import decode_trace
    from hil_scripts.trace.reader import Trace, Damage
    sent, _, db = _drive_secoc(["resync:PLANT_Speeds:20ms@2.010s+25ms"])
    clock = VirtualClock(db)
    stamps = [clock.stamp(m) for m in sent]
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))  # never back in time
    assert stamps[-1] == pytest.approx(2.059, abs=1e-4)
    for m, t in zip(sent, stamps):
        m.timestamp = t
    dec = decode_trace(Trace(Path("x.log"), "candump", sent, Damage()), db)
    assert dec.plant_restarts == [] and dec.n_rows == 60
    # a SimTime that stays back is the plant's (e.g. a second recording) and continues the rows
    again, _, _ = _drive_secoc([], n=5, k0=1000)
    for j, m in enumerate(again):
        m.timestamp = 2.1 + j * 1e-4
    dec = decode_trace(Trace(Path("x.log"), "candump", sent + again, Damage()), db)
    assert len(dec.plant_restarts) == 1 and dec.n_rows == 65


def test_out_of_range_frame_is_dropped_by_the_tcu():
    from tcu.tcu_frames import TcuCanIO
    sp, _ = _drive(["nan:PLANT_Speeds.TurbineSpeed@0.020s+10ms"])
    io = TcuCanIO(start_s=0.0)
    for i, f in enumerate(sp[:35]):
        io.receive(f, i * 1e-3)
        if i == 20:
            assert io.latest.turbine == pytest.approx(300, abs=0.05)
        if i == 26:
            assert io.faults(i * 1e-3)["speed_timeout"]  # 3 ms of implausible frames only
    assert io.counters.out_of_range["PLANT_Speeds"] == 10
    assert not io.faults(34e-3)["speed_timeout"]


def test_faults_seen_from_frames():
    sp, _ = _drive(["stop:PLANT_Speeds@0.010s+8ms", "corrupt-crc:PLANT_Speeds:1@0.030s+1ms"], n=40)
    frames = []
    codec = Codec()
    for k in range(40):
        t, s = _plant_frames(codec, k)
        t.timestamp = k * 1e-3
        frames.append(t)
    it = iter(sp)
    out = []
    j = 0
    # rebuild a trace: every Time frame followed by the speeds frame that went on the wire at that step
    for k in range(40):
        out.append(frames[k])
        if not 0.010 <= k * 1e-3 < 0.018 - 1e-9:
            m = next(it)
            m.timestamp = k * 1e-3 + 1e-6
            out.append(m)
            j += 1
    seen = {(f["kind"], f["message"]): f for f in faults_seen(out)}
    to = seen[("timeout", "PLANT_Speeds")]
    # last frame at 9 ms; timed out 3.5 periods later (3 + the receivers' half-period tolerance)
    assert to["first_detected_s"] == pytest.approx(0.0125, abs=1e-5) and to["recovered_s"] == pytest.approx(0.018, abs=1e-5)
    assert seen[("counter", "PLANT_Speeds")]["first_detected_s"] == pytest.approx(0.018, abs=1e-5)
    assert seen[("corrupt-crc", "PLANT_Speeds")]["first_detected_s"] == pytest.approx(0.030, abs=1e-5)


# --- end to end: the fault matrix ----------------------------------------------------------
def hil_run(out: Path, *extra, mode="lockstep", timeout=150, expect_rc=(0,)) -> dict:
    """One `tcu-hil run`; its exit code must be one of expect_rc (0: shift completed,
    1: not completed; 2, a failed node or bad input, is never expected)."""
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", mode, "--out", str(out), "--no-netns",
            "--no-plots", "--after-shift", "0.1", *extra]
    done = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert done.returncode in expect_rc, f"run exit {done.returncode}, expected {expect_rc}:\n{done.stdout}\n{done.stderr}"
    s = json.loads((out / "summary.json").read_text())
    s["_stdout"] = done.stdout
    return s


def seen(s, kind, message=None):
    return [f for f in s["faults"] if f["kind"] == kind and (message is None or f["message"] == message)]


def first(s, kind, message=None):
    hits = seen(s, kind, message)
    assert hits, f"no {kind} {message} in {s['faults']}"
    return hits[0]


def trace(out: Path):
    return list(can.LogReader(str(out / "trace.log")))


def decoded(frames, name):
    m = DB.get_message_by_name(name)
    rows = []
    for f in frames:
        if f.arbitration_id == m.frame_id and len(f.data) == m.length:
            rows.append((f.timestamp, m.decode(bytes(f.data), decode_choices=False)))
    return rows


def no_trace_loss(s):
    """Every frame that went on the wire is in the trace, no more and no less: for each message,
    what its sender put on the wire (its fault bus's count where it has one: sent less what
    the fault kept off the wire) plus what the injector sent with that ID."""
    inj = s.get("injected") or {}
    wire = {}
    for side in ("by_tcu", "by_plant"):
        wire.update((inj.get(side) or {}).get("on_wire", {}))
    extra = {}
    for f in inj.get("by_injector") or []:
        spec = parse_fault(f["fault"])
        if spec.message:
            extra[spec.message] = extra.get(spec.message, 0) + f["frames"]
    for name, row in s["frames"].items():
        if name.startswith("_"):
            continue
        assert row["in_trace"] == wire.get(name, row["sent"]) + extra.get(name, 0), (name, row, wire.get(name))
    assert s["frames"]["PLANT_Speeds"]["in_trace"] > 1000


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    if netns_unavailable_reason() is not None:
        pytest.skip(netns_unavailable_reason())
    return tmp_path_factory.mktemp("faults")


@needs_netns
def test_stop_speeds_in_inertia_aborts_by_ramp_and_recovers(matrix):
    out = matrix / "stop"
    s = hil_run(out, "--fault", f"stop:PLANT_Speeds@{INERTIA}s+50ms")
    to = first(s, "timeout", "PLANT_Speeds")
    assert INERTIA <= to["first_detected_s"] <= INERTIA + 0.004 + 1e-6
    assert to["recovered_s"] == pytest.approx(INERTIA + 0.050, abs=0.0015)
    fl = first(s, "tcu-flag", "Fault_SpeedTimeout")
    assert 0 < fl["first_detected_s"] - INERTIA <= 0.014 + 1e-3  # written: <= 14 ms
    assert fl["recovered_s"] is not None and fl["recovered_s"] <= INERTIA + 0.050 + 0.012
    ramp = first(s, "tcu-phase", "abort_ramp")  # safe state for a fault in the inertia phase
    assert ramp["recovered_s"] is not None
    assert not seen(s, "tcu-phase", "abort_return")
    assert s["shift_completed"]  # the ramp finished the engagement, 2nd gear
    assert s["injected"]["by_plant"]["faults"][0]["injected"] == 50
    no_trace_loss(s)


@needs_netns
def test_stop_speeds_in_fill_returns_to_first_then_shifts_again(matrix):
    s = hil_run(matrix / "stop_fill", "--fault", f"stop:PLANT_Speeds@{FILL}s+30ms")
    ret = first(s, "tcu-phase", "abort_return")
    assert 0 < ret["first_detected_s"] - FILL <= 0.015
    assert ret["recovered_s"] is not None
    assert s["shift_completed"]  # re-requested by the shift map once speeds are back
    no_trace_loss(s)


@needs_netns
def test_freeze_valve_counter_deenergizes_valves(matrix):
    out = matrix / "freeze"
    s = hil_run(out, "--fault", f"freeze-counter:TCU_ValveCmd@{INERTIA}s+40ms")
    de = first(s, "plant-deenergized")
    assert 0 < de["first_detected_s"] - INERTIA <= 0.006 + 1e-6  # timeout 4 ms after T + the next PLANT_Truth
    assert de["recovered_s"] is not None and de["recovered_s"] - (INERTIA + 0.040) <= 0.003
    assert first(s, "counter", "TCU_ValveCmd")["count"] >= 39
    # safe state: the plant applied 0 A while de-energized
    p = node_record(out, "plant")
    deen = p["deenergized"].astype(bool)
    assert deen.any() and np.all(p["cmd_a_a"][deen] == 0) and np.all(p["cmd_b_a"][deen] == 0)
    assert s["frames"]["TCU_ValveCmd"]["e2e_rejected"] >= 39
    no_trace_loss(s)


@needs_netns
def test_random_drop_and_corrupt_reproducible(matrix):
    args = ("--fault", "drop:PLANT_Speeds:0.02", "--fault", "corrupt-crc:PLANT_Speeds:0.01", "--fault-seed", "7")
    a = hil_run(matrix / "drop1", *args)
    hil_run(matrix / "drop2", *args)
    pa = [(m.arbitration_id, bytes(m.data)) for m in trace(matrix / "drop1")]
    pb = [(m.arbitration_id, bytes(m.data)) for m in trace(matrix / "drop2")]
    assert per_message(pa) == per_message(pb)  # seeded, lockstep: bit for bit, message by message
    crc = first(a, "corrupt-crc", "PLANT_Speeds")
    inj = {d["fault"]: d["injected"] for d in a["injected"]["by_plant"]["faults"]}
    assert crc["count"] == inj["corrupt-crc:PLANT_Speeds:0.01"] > 5
    # each lost frame makes the next one a counter jump, seen by the TCU and in the trace
    assert first(a, "counter", "PLANT_Speeds")["count"] >= inj["drop:PLANT_Speeds:0.02"] // 2
    assert first(a, "tcu-flag", "Fault_SpeedE2E")
    rej = a["frames"]["PLANT_Speeds"]["e2e_rejected"]
    assert rej == first(a, "corrupt-crc", "PLANT_Speeds")["count"] + first(a, "counter", "PLANT_Speeds")["count"]
    no_trace_loss(a)


@needs_netns
def test_nan_dlc_delay_held_without_timeout(matrix):
    out = matrix / "nan"
    t_dlc, t_delay = round(INERTIA + 0.05, 3), round(INERTIA + 0.15, 3)
    s = hil_run(out, "--fault", f"nan:PLANT_Speeds.TurbineSpeed@{INERTIA}s", "--fault", f"dlc:PLANT_Speeds:4@{t_dlc}s",
                "--fault", f"delay:TCU_ValveCmd:2ms@{t_delay}s+50ms")
    oor = first(s, "out-of-range", "PLANT_Speeds.TurbineSpeed")
    assert oor["first_detected_s"] == pytest.approx(INERTIA, abs=0.0011) and oor["count"] == 1
    assert s["frames"]["PLANT_Speeds"]["out_of_range"] == 1  # the TCU dropped it
    assert first(s, "dlc", "PLANT_Speeds")["first_detected_s"] == pytest.approx(t_dlc, abs=0.0011)
    assert s["frames"]["_tcu"]["malformed_frames"] == 1
    assert not seen(s, "timeout") and not seen(s, "tcu-flag", "Fault_SpeedTimeout")
    assert not seen(s, "plant-deenergized")  # 2 ms delay: inside the 3 ms timeout
    assert not seen(s, "tcu-phase")
    assert s["shift_completed"] and s["max_abs_slip_error_rad_s"] < 15
    tcu = node_record(out, "tcu")
    assert np.all(tcu["in_turbine_speed_rad_s"] < 1000)  # the implausible value was never used
    no_trace_loss(s)


@needs_netns
def test_spoof_flood_unknown_never_move_a_valve(matrix):
    out = matrix / "spoof"
    start, span = round(FILL - 0.05, 3), round(LOCKUP - FILL + 0.2, 3)
    s = hil_run(out, "--fault", f"spoof:TCU_ValveCmd@{start}s+{span}s", "--fault",
                f"flood:0x000:1000/s@{round(start - 0.1, 3)}s+{span}s", "--fault", "unknown-id:0x7FF:100/s")
    frames = trace(out)
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x000) > 500 and ids.count(0x7FF) > 100
    assert first(s, "unknown-id", "0x000") and first(s, "unknown-id", "0x7FF")
    n_spoof = s["injected"]["by_injector"][0]["frames"]
    assert n_spoof > 50
    assert s["frames"]["TCU_ValveCmd"]["e2e_rejected"] >= n_spoof - 2  # every spoofed frame rejected by the plant
    p = node_record(out, "plant")
    assert p["cmd_a_a"].max() <= 1.0 + 1e-9 and p["cmd_b_a"].max() <= 1.0 + 1e-9  # spoof carries 1.2 A
    # every applied command is one the TCU sent
    tcu = node_record(out, "tcu")
    sent = set(np.round(tcu["valve_b_current_a"], 4)) | {0.0}
    assert set(np.round(p["cmd_b_a"], 4)) <= sent
    assert not seen(s, "plant-deenergized") and not seen(s, "tcu-flag", "Fault_SpeedTimeout")
    assert s["shift_completed"]


def realtime_kill_run(request, out: Path, check, *extra, expect_rc) -> None:
    """Run and judge with check(summary, out). A realtime run shares the machine with
    everything else on it: a run whose check fails is a miss, tried again by the rule of
    tests/realtime.py (a second miss in runs the host did not disturb fails, never a skip)."""
    def attempt(i):
        o = out / f"try{i}"
        s = None
        try:
            s = hil_run(o, *extra, mode="realtime", expect_rc=expect_rc)
            check(s, o)
        except AssertionError as exc:
            return None, [f"{exc}".splitlines()[0] or repr(exc)] + host_disturbance(s)
        return s, []
    retry(request, attempt)


def last_frame_s(out: Path, name: str, before_s: float) -> float:
    """SimTime of the last frame of ``name`` before ``before_s``, on the time base of
    faults_seen (a wall-clock trace is mapped to SimTime at its first PLANT_Time frame)."""
    frames = trace(out)
    t_map = decoded(frames, "PLANT_Time")
    wall0, sim0 = t_map[0][0], t_map[0][1]["SimTime"]
    fid = DB.get_message_by_name(name).frame_id
    ts = [sim0 + f.timestamp - wall0 for f in frames if f.arbitration_id == fid]
    return max(t for t in ts if t < before_s)


# What docs/faults.md promises for a killed node in realtime: its peer times the frame out
# more than 3.5 periods after the last valid one (3 periods, half a period of tolerance), at
# its own first tick after that (the two loops are not aligned: up to a period later), and
# the trace shows it in the next frame that carries the flag: PLANT_Truth (the step that
# tick starts, published with the next tick) for the plant, TCU_Status (10 ms) for the TCU.
# A frame leaves in the idle time after its tick: PUBLISH_S of it is allowed.
TIMEOUT_S = 0.0035
DETECT_BY_S = TIMEOUT_S + 0.001
SHOWN_BY = {"PLANT_Truth": 0.001, "TCU_Status": 0.010}
PUBLISH_S = 0.0005


@pytest.mark.realtime
@needs_netns
def test_kill_tcu_deenergizes_then_restart(request, matrix):
    t_kill, t_restart = INERTIA, round(INERTIA + 0.3, 3)

    def check(s, out):
        assert s["injected"]["killed"] == ["tcu"] and s["injected"]["restarted"] == ["tcu"]
        kill_t = s["injected"]["events"][0]["at_s"]
        # the fault injected: the TCU's frames stop at the kill ...
        silent = first(s, "node-silent", "TCU")
        assert kill_t <= silent["first_detected_s"]
        # ... and the plant de-energizes both valves 4 ms after the TCU's last command, as
        # docs/faults.md says, and not before it
        de = first(s, "plant-deenergized")
        last = last_frame_s(out, "TCU_ValveCmd", de["first_detected_s"])
        late = de["first_detected_s"] - last
        assert TIMEOUT_S <= late <= DETECT_BY_S + SHOWN_BY["PLANT_Truth"] + PUBLISH_S, \
            f"de-energized {late * 1e3:.1f} ms after the last command (docs/faults.md: 3.5-6 ms)"
        assert de["recovered_s"] is not None and de["recovered_s"] > kill_t + 0.2
        # nothing else went wrong: no PLANT_Speeds timeout at the TCU, no frame rejected
        assert not seen(s, "timeout", "PLANT_Speeds") and not seen(s, "corrupt-crc")
        # the recorder kept everything (every PLANT_Time the plant sent) and the plant kept
        # publishing through the kill and the restart; the trace reviews
        assert s["frames"]["PLANT_Time"]["in_trace"] == s["frames"]["PLANT_Time"]["sent"]
        rows = decoded(trace(out), "PLANT_Time")
        t = np.array([ts for ts, _ in rows]) - rows[0][0] + rows[0][1]["SimTime"]  # review's time base
        assert np.any(t < kill_t) and np.any(t > de["recovered_s"])
        from hil_scripts.results.review import review
        rs, _ = review(out / "trace.log", out / "review")
        assert rs["duration_s"] > 3.0
    # the killed TCU's shift is lost; the new one starts in 1st and may shift again (0) or not (1)
    realtime_kill_run(request, matrix / "kill_tcu", check, "--kill", f"tcu@{t_kill}s", "--restart",
                      f"tcu@{t_restart}s", "--max-duration", "4.5", expect_rc=(0, 1))


@pytest.mark.realtime
@needs_netns
def test_kill_plant_tcu_aborts_and_survives(request, matrix):
    t_kill, t_restart = INERTIA, round(INERTIA + 0.25, 3)

    def check(s, out):
        kill_t = s["injected"]["events"][0]["at_s"]
        silent = first(s, "node-silent", "PLANT")
        assert kill_t <= silent["first_detected_s"]
        # the TCU's speed timeout 4 ms after the last PLANT_Speeds, in the next TCU_Status
        fl = first(s, "tcu-flag", "Fault_SpeedTimeout")
        late = fl["first_detected_s"] - last_frame_s(out, "PLANT_Speeds", fl["first_detected_s"])
        assert TIMEOUT_S <= late <= DETECT_BY_S + SHOWN_BY["TCU_Status"] + PUBLISH_S, \
            f"speed timeout shown {late * 1e3:.1f} ms after the last PLANT_Speeds (docs/faults.md: 3.5-15 ms)"
        assert first(s, "tcu-phase")["message"] in ("abort_ramp", "abort_return", "fault")
        assert first(s, "plant-restart")
        assert fl["recovered_s"] is not None  # speeds back from the new plant
        assert not seen(s, "plant-deenergized")  # the TCU never stopped commanding
        assert s["end_reason"] in ("shift completed", "max duration") and "metrics_unavailable" in s
    realtime_kill_run(request, matrix / "kill_plant", check, "--kill", f"plant@{t_kill}s", "--restart", f"plant@{t_restart}s",
                      "--max-duration", "6", expect_rc=(1,))
