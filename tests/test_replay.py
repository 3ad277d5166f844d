"""`tcu-hil replay`: the golden lockstep trace (tests/data/golden_lockstep.log.gz) replayed
through TcuCanIO + TcuLogic gives the recorded commands bit for bit.

THIS IS A REGRESSION TEST OF THE CONTROLLER: it fails when tcu/ (logic, observer, controller,
receive path) or the shipped calibration computes different commands from the same plant
frames. If that change is intended, regenerate the golden trace deliberately with
`hil_scripts/tools/make_golden.sh` and commit it saying which behaviour change it records.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from dbc import load_database
from hil_scripts.cli import main
from hil_scripts.results.replay_report import run_replay
from hil_scripts.trace.replay import COMMAND_SIGNALS, detect_mode
from hil_scripts.trace.reader import read_trace

DATA = Path(__file__).resolve().parent / "data"
GOLDEN = DATA / "golden_lockstep.log.gz"
REGEN = "if the controller change is intended, regenerate with hil_scripts/tools/make_golden.sh"


@pytest.fixture(scope="module")
def golden_replay(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    return out, run_replay(GOLDEN, out)


def test_golden_lockstep_trace_replays_to_identical_commands(golden_replay):
    out, rep = golden_replay
    assert rep["mode"] == "lockstep" and rep["controller"] == "ofb-int"
    assert rep["first_divergence_s"] is None, f"commands diverge at {rep['first_divergence_s']} s; {REGEN}"
    for s, v in rep["max_abs_diff"].items():
        assert v == 0.0, f"{s}: max |diff| {v}; {REGEN}"
    assert rep["valve_cmd_frames_compared"] > 3000
    assert rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"], REGEN
    assert rep["recorded_steps_without_replay"] == 0
    assert rep["identical"]
    assert json.loads((out / "replay.json").read_text())["first_divergence_s"] is None
    assert (out / "replay.png").stat().st_size > 10_000


def test_changed_gain_shows_a_difference(tmp_path):
    cal = tmp_path / "gain.toml"
    cal.write_text("[slip_controller]\nkappa1_per_s = 60.0\n")
    rep = run_replay(GOLDEN, tmp_path / "out", calibration=cal)
    assert rep["max_abs_diff"]["ValveB_Current"] > 1e-3
    assert rep["max_abs_diff"]["ValveA_Current"] == 0.0  # A is open in the inertia phase
    summary = json.loads((DATA / "golden_lockstep_summary.json").read_text())["shifts"][0]
    # the slip controller acts in the inertia phase only: the first difference is its first sample
    assert rep["first_divergence_s"] == pytest.approx(summary["inertia_start_s"], abs=0.0015)
    assert not rep["identical"]
    assert (tmp_path / "out" / "replay.png").stat().st_size > 10_000
    assert rep["calibration"] == str(cal)


def test_mode_detection():
    db = load_database()
    assert detect_mode(read_trace(GOLDEN), db) == "lockstep"


def test_realtime_style_replay_runs(tmp_path):
    """Wall-clock timestamps (as a realtime run or a real candump): the per-command replay
    (realtime mode) takes each recorded frame at its time. On a lockstep trace, whose frames
    come in step order, it must give the very commands the lockstep replay gives: every
    TCU_ValveCmd identical."""
    import gzip
    lines = gzip.decompress(GOLDEN.read_bytes()).decode().splitlines()
    shifted = tmp_path / "wall.log"
    shifted.write_text("\n".join(f"({float(ln.split()[0][1:-1]) + 1.7e9:.6f}) {ln.split(' ', 1)[1]}"
                                 for ln in lines) + "\n")
    rep = run_replay(shifted, tmp_path / "out", plots=False)
    assert rep["mode"] == "realtime"
    assert rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"] > 3000
    assert rep["identical"] and rep["first_divergence_s"] is None
    assert all(rep["max_abs_diff"][s] == 0.0 for s in COMMAND_SIGNALS)
    assert rep["recorded_steps_without_replay"] == rep["replayed_steps_without_record"] == 0


def test_realtime_replay_takes_every_power_on_command_before_the_first_tick(tmp_path):
    """A realtime TCU sends its power-on command every period until the plant's first
    PLANT_Speeds, and the recorder may see the last one after those speeds (two senders'
    frames interleave). The golden trace on wall-clock time, with two more power-on commands
    (one of them after the first PLANT_Speeds; every TCU_ValveCmd's E2E counter and CRC
    renumbered as the TCU would have sent them): each is a power-on command in the replay,
    not a tick, and every command is still identical."""
    import can
    from dbc.codec import Codec
    from dbc.messages import SPEEDS, VALVE_CMD
    db = load_database()
    valve, speeds = db.get_message_by_name(VALVE_CMD), db.get_message_by_name(SPEEDS)
    frames = list(read_trace(GOLDEN).frames)
    first_speeds = next(i for i, m in enumerate(frames) if m.arbitration_id == speeds.frame_id)
    assert frames[0].arbitration_id == valve.frame_id  # the golden run's one power-on command
    extra = [(1, frames[0]), (first_speeds + 1, frames[0])]
    for at, like in reversed(extra):
        frames.insert(at, can.Message(timestamp=frames[at - 1].timestamp, arbitration_id=like.arbitration_id,
                                      data=like.data, is_extended_id=False))
    codec = Codec(db)
    for m in frames:  # the counters and CRCs of the commands as sent
        if m.arbitration_id == valve.frame_id:
            m.data = bytearray(codec.encode(VALVE_CMD, valve.decode(bytes(m.data), decode_choices=False)))
    path = tmp_path / "wall.log"
    with can.CanutilsLogWriter(str(path)) as w:
        for m in frames:
            m.timestamp += 1.7e9
            w.on_message_received(m)
    rep = run_replay(path, tmp_path / "out", plots=False)
    assert rep["mode"] == "realtime"
    assert rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"] > 3000
    assert rep["identical"] and rep["first_divergence_s"] is None


def test_cli_exit_codes_and_errors(tmp_path, capsys):
    cal = tmp_path / "gain.toml"
    cal.write_text("[slip_controller]\nkappa2_per_s = 150.0\n")
    assert main(["replay", str(GOLDEN), "--out", str(tmp_path / "a"), "--calibration", str(cal), "--no-plots"]) == 1
    out = capsys.readouterr().out
    assert "first divergence" in out
    assert main(["replay", str(tmp_path / "missing.log"), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such file" in err[0]
    bad_cal = tmp_path / "bad.toml"
    bad_cal.write_text("[nonsense]\nx = 1\n")
    assert main(["replay", str(GOLDEN), "--out", str(tmp_path / "c"), "--calibration", str(bad_cal)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown section" in err[0]


@pytest.mark.skipif(__import__("dbc.netns", fromlist=["x"]).netns_unavailable_reason() is not None,
                    reason="needs a private network namespace for the lockstep run")
def test_lockstep_trace_with_lost_speed_frames_replays_exactly(tmp_path):
    """Frames dropped on the wire: the TCU took those steps on the next PLANT_Time, and so
    does the replay, so the commands still match one for one."""
    from tests.test_hil_run import hil_run
    run = tmp_path / "run"
    hil_run(run, mode="lockstep", extra=("--fault", "drop:PLANT_Speeds:0.02", "--after-shift", "0.1"))
    rep = run_replay(run / "trace.log", tmp_path / "replay")
    assert rep["mode"] == "lockstep" and rep["first_divergence_s"] is None, rep["first_divergence_s"]
    assert all(v == 0.0 for v in rep["max_abs_diff"].values()), rep["max_abs_diff"]
    assert rep["recorded_steps_without_replay"] == 0


def assert_replays_frame_for_frame(lines: list[str], tmp_path: Path) -> None:
    """A reordered copy of the golden trace (its candump lines) replays as the trace does:
    identical commands and TCU_Debug/TCU_Status values, every step placed."""
    trace = tmp_path / "reordered.log"
    trace.write_text("".join(lines))
    rep = run_replay(trace, tmp_path / "replay", plots=False)
    assert rep["identical"] and rep["first_divergence_s"] is None, rep["first_divergence_s"]
    assert all(v == 0.0 for v in rep["max_abs_diff"].values()), rep["max_abs_diff"]
    assert rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"] > 3000
    assert rep["recorded_steps_without_replay"] == 0


def test_a_marker_recorded_after_the_next_steps_speeds_keeps_its_step(tmp_path):
    """The other way round: the plant takes its next step on the TCU's marker (TCU_Debug in
    classic-1m), and the recorder's copy of that marker may come after the plant's frames of
    the next step (seen in a run with lost speed frames: the replay then put every later
    TCU_Debug one slot late, for the rest of the run). Here the TCU_Debug of every 41st step
    of the golden trace is written after the next step's PLANT_Speeds: the replay places each
    at its own step and stays identical frame for frame."""
    import gzip
    lines = gzip.open(GOLDEN, "rt").read().splitlines(keepends=True)
    ids = [ln.split()[2][:4] if "#" in ln else "" for ln in lines]
    speeds = [i for i, x in enumerate(ids) if x == "0A0#"]
    moved = 0
    for a, b in list(zip(speeds, speeds[1:]))[::41]:
        debug = [i for i in range(a + 1, b) if ids[i] == "5A0#"]
        if debug:
            lines.insert(b, lines.pop(debug[-1]))  # now right after the next PLANT_Speeds
            ids.insert(b, ids.pop(debug[-1]))
            moved += 1
    assert moved > 80
    assert_replays_frame_for_frame(lines, tmp_path)


def test_an_answer_recorded_before_its_speeds_frame_keeps_its_step(tmp_path):
    """Multicast loopback delivers a frame to each socket in turn; a host pause in between can
    let the recorder see the TCU's answer to step k before step k's PLANT_Speeds. Every 41st
    step of the golden trace (fill, inertia and lock-up alike) is written in that order here:
    the replay places each answer at its own step and stays identical frame for frame."""
    import gzip
    lines = gzip.open(GOLDEN, "rt").read().splitlines(keepends=True)
    speeds = [i for i, ln in enumerate(lines) if "#" in ln and ln.split()[2].startswith("0A0#")]
    moved = 0
    for i in speeds[::41]:
        j = i + 1  # the TCU's frames of the step follow its PLANT_Speeds
        while j < len(lines) and lines[j].split()[2][:4] in ("0A1#", "5A0#", "1A1#"):
            j += 1
        if j > i + 1:
            lines.insert(j - 1, lines.pop(i))
            moved += 1
    assert moved > 80
    assert_replays_frame_for_frame(lines, tmp_path)
