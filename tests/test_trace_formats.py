"""Trace formats and long runs: the recorder's MF4/BLF/ASC (made from its candump journal),
rotation, a killed recorder, Ctrl-C.

- The golden lockstep trace (tests/data) as MF4 reviews to the very summary of its candump
  log (bit for bit, every key but the file's name and format), replays to identical
  commands, and decodes in asammdf (MDF.extract_bus_logging with our DBC) to cantools'
  values; as ASC the same summary, as BLF the same but for ns in the period statistics
  (python-can's BLFWriter truncates each timestamp to a whole ns).
- Rotation: every frame in exactly one part, parts in order, by duration and by size; a
  rotated lockstep run's parts concatenate to the unrotated golden trace, message by message.
- A recorder SIGKILLed mid-run: the run goes on, its journal keeps everything flushed before
  the kill (at most the last 2 ms batch is lost), and the launcher makes the MF4 from it.
- Ctrl-C (SIGINT to the run's process group, as a terminal sends it) in an fd-secoc run:
  exit 130, trace (log and MF4, the FD frames with their flags), summary and plot written
  for what ran, no process left.

Cost here (2 cores, shared): ~4 lockstep runs (10-20 s each on a quiet machine) and three
reviews of the golden trace.
"""
from __future__ import annotations

import gzip
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from dbc import DBC_PATH
from dbc.netns import netns_command, netns_unavailable_reason
from dbc.profiles import get_profile
from hil_scripts.nodes.recorder import PartLogger, convert_part, journal_parts, parse_rotate
from hil_scripts.results.replay_report import run_replay
from hil_scripts.results.review import review
from tests.terminal import foreground

DATA = Path(__file__).resolve().parent / "data"
ROOT = Path(__file__).resolve().parents[1]
NETNS = pytest.mark.skipif(netns_unavailable_reason() is not None,
                           reason=f"needs a private network namespace: {netns_unavailable_reason()}")


@pytest.fixture(scope="module")
def golden(tmp_path_factory) -> Path:
    """The golden lockstep trace converted by the recorder's own converter: trace.log/.mf4/.blf/.asc."""
    d = tmp_path_factory.mktemp("golden")
    (d / "trace.log").write_bytes(gzip.decompress((DATA / "golden_lockstep.log.gz").read_bytes()))
    convert_part(d / "trace.log", ("log", "mf4", "blf", "asc"), DBC_PATH)
    return d


@pytest.fixture(scope="module")
def golden_frames(golden) -> list[can.Message]:
    return list(can.LogReader(str(golden / "trace.log")))


def _comparable(summary: dict) -> dict:
    s = json.loads(json.dumps(summary))
    for k in ("path", "format", "lines"):
        s["trace"].pop(k)
    return s


def per_message(frames) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = {}
    for m in frames:
        out.setdefault(m.arbitration_id, []).append(bytes(m.data))
    return out


def test_mf4_asc_blf_review_as_the_log(golden, tmp_path):
    ref, _ = review(golden / "trace.log", tmp_path / "log", plots=False)
    mf4, _ = review(golden / "trace.mf4", tmp_path / "mf4", plots=False)
    assert mf4["trace"]["format"] == "MF4" and mf4["trace"]["frames"] == ref["trace"]["frames"] > 10000
    assert _comparable(mf4) == _comparable(ref)  # bit for bit
    asc, _ = review(golden / "trace.asc", tmp_path / "asc", plots=False)
    assert _comparable(asc) == _comparable(ref)
    blf, _ = review(golden / "trace.blf", tmp_path / "blf", plots=False)
    a, b = _comparable(blf), _comparable(ref)
    assert {k: v for k, v in a.items() if k != "messages"} == {k: v for k, v in b.items() if k != "messages"}
    for name, row in b["messages"].items():
        for k, v in row.items():
            if isinstance(v, float):
                assert a["messages"][name][k] == pytest.approx(v, rel=0, abs=1e-5), (name, k)  # ms: 10 ns
            else:
                assert a["messages"][name][k] == v, (name, k)


def test_mf4_replays_to_identical_commands(golden, tmp_path):
    rep = run_replay(golden / "trace.mf4", tmp_path, plots=False)
    assert rep["trace"]["format"] == "MF4" and rep["mode"] == "lockstep"
    assert rep["identical"] and rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"] > 3000
    assert rep["first_divergence_s"] is None


def test_mf4_layout_and_asammdf_decode_equal_cantools(golden, golden_frames):
    """ASAM MDF 4 bus logging: CAN_DataFrame with the frames, the DBC attached; asammdf's
    extract_bus_logging with our DBC gives each signal as cantools decodes it, at the same times."""
    from asammdf import MDF
    import cantools
    mdf = MDF(golden / "trace.mf4")
    assert [a.file_name for a in mdf.attachments] == [DBC_PATH.name]
    raw = mdf.get("CAN_DataFrame")
    assert len(raw.samples) == len(golden_frames)
    assert np.array_equal(raw.samples["CAN_DataFrame.ID"], [m.arbitration_id for m in golden_frames])
    ext = mdf.extract_bus_logging({"CAN": [(str(DBC_PATH), 0)]})
    db = cantools.database.load_file(str(DBC_PATH))
    checked = 0
    for msg in db.messages:
        frames = [m for m in golden_frames if m.arbitration_id == msg.frame_id]
        if not frames or msg.name.startswith("DIAG"):
            continue
        for sig in msg.signals:
            s = ext.get(f"CAN0.{msg.name}.{sig.name}")
            want = [msg.decode(bytes(m.data))[sig.name] for m in frames]
            if sig.choices:  # asammdf gives the value table's text, as cantools does
                assert [x.decode() for x in s.samples] == [str(v) for v in want], (msg.name, sig.name)
            else:
                assert np.allclose(s.samples.astype(float), want, rtol=0, atol=1e-9), (msg.name, sig.name)
            assert np.allclose(s.timestamps, [m.timestamp for m in frames], rtol=0, atol=1e-9), (msg.name, sig.name)
            checked += 1
    assert checked >= 40


def test_rotation_keeps_every_frame_once(golden_frames, tmp_path):
    for rotate, name in (("500ms", "d"), ("64kB", "s")):
        closed = []
        base = tmp_path / name / "trace.log"
        base.parent.mkdir()
        w = PartLogger(base, parse_rotate(rotate), on_close=closed.append, channel="vcan0")
        for m in golden_frames:
            w.on_message_received(can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, data=m.data,
                                              is_extended_id=False))
        w.stop()
        parts = journal_parts(base)
        assert parts == closed == [base.with_name(f"trace_{i:04d}.log") for i in range(1, len(parts) + 1)]
        assert len(parts) >= 7 and not base.exists()
        got = [list(can.LogReader(str(p))) for p in parts]
        flat = [m for g in got for m in g]
        assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in flat] == \
            [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in golden_frames]
        if name == "d":  # part k: [t0 + (k-1) D, t0 + k D)
            t0 = golden_frames[0].timestamp
            for k, g in enumerate(got):
                assert all(k * 0.5 <= m.timestamp - t0 < (k + 1) * 0.5 for m in g), k
        else:
            assert all(p.stat().st_size < 64_000 + 200 for p in parts)


@pytest.mark.parametrize("text, expect", [("50MB", (50_000_000, 0.0)), ("1GiB", (2**30, 0.0)), ("10min", (0, 600.0)),
                                          ("500ms", (0, 0.5)), ("2h", (0, 7200.0))])
def test_rotate_spec(text, expect):
    assert parse_rotate(text) == expect


@pytest.mark.parametrize("text", ["10", "0s", "1kB", "5 parsecs", ""])
def test_rotate_spec_refused_in_one_line(text, tmp_path, capsys):
    from hil_scripts.cli import main
    assert main(["run", "--rotate", text, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rotate" in err[0] and "expected a part size" in err[0], err


def test_trace_format_refused_in_one_line(tmp_path, capsys):
    from hil_scripts.cli import main
    assert main(["run", "--trace-format", "log,mdf", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'mdf'" in err[0] and "log, mf4, blf, asc" in err[0], err


# --- runs -------------------------------------------------------------------------------------
def _argv(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "lockstep", "--after-shift", "0.3",
            "--out", str(out), "--no-netns", *extra]


def _start(out: Path, *extra: str) -> subprocess.Popen:
    # a session of its own: its process group is the terminal's foreground group here
    return subprocess.Popen(foreground(netns_command(_argv(out, *extra))), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _wait_for_lines(path: Path, n: int, proc: subprocess.Popen, timeout_s: float = 120.0) -> int:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists():
            lines = path.read_bytes().count(b"\n")
            if lines >= n:
                return lines
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.05)
    raise AssertionError(f"{path}: fewer than {n} lines after {timeout_s:g} s")


def _processes_of(out: Path) -> list[str]:
    """Processes whose command line names the run's folder (every node's does)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if str(out) in cmd and int(pid) != os.getpid():
            found.append(f"{pid}: {cmd[:120]}")
    return found


@NETNS
def test_rotated_run_concatenates_to_the_unrotated(golden, golden_frames, tmp_path):
    """A lockstep run with --rotate 1s and mf4: its parts, concatenated, carry message by
    message the payloads of the (unrotated) golden trace, the same run; the MF4 parts the same
    frames as the log parts."""
    out = tmp_path / "run"
    done = subprocess.run(netns_command(_argv(out, "--rotate", "1s", "--trace-format", "log,mf4", "--no-plots")),
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    s = json.loads((out / "summary.json").read_text())
    logs = sorted(out.glob("trace_*.log"))
    mf4s = sorted(out.glob("trace_*.mf4"))
    assert len(logs) == len(mf4s) >= 3 and not (out / "trace.log").exists()
    assert s["trace_files"] == [p.name for p in logs] + [p.name for p in mf4s]
    frames = [m for p in logs for m in can.LogReader(str(p))]
    assert per_message(frames) == per_message(golden_frames)
    from_mf4 = [m for p in mf4s for m in can.LogReader(str(p))]
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in from_mf4] == \
        [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in frames]
    assert s["shift_completed"] and s["faults"] == []
    assert all(r["in_trace"] == r["sent"] for n, r in s["frames"].items() if not n.startswith("_"))
    # `tcu-hil review trace_*.mf4`: the parts as one trace, the figures of the unrotated log
    from hil_scripts.cli import main
    assert main(["review", *map(str, mf4s), "--out", str(tmp_path / "rev"), "--no-plots"]) == 0
    parts = json.loads((tmp_path / "rev" / "summary.json").read_text())
    assert parts["trace"]["format"] == f"MF4 ({len(mf4s)} parts)"
    ref, _ = review(golden / "trace.log", tmp_path / "ref", plots=False)
    assert parts["shifts"] == json.loads(json.dumps(ref["shifts"])) and parts["e2e"] == ref["e2e"]


@NETNS
def test_recorder_killed_mid_run(golden_frames, tmp_path):
    out = tmp_path / "run"
    proc = _start(out, "--trace-format", "log,mf4", "--no-plots")
    flushed = _wait_for_lines(out / "trace.log", 8000, proc)
    recorders = [int(x.split(":")[0]) for x in _processes_of(out) if "hil_scripts.nodes.recorder" in x]
    assert len(recorders) == 1, _processes_of(out)
    before = (out / "trace.log").read_bytes()
    os.kill(recorders[0], signal.SIGKILL)
    text = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, text
    assert "recorder died (exit code -9); the run goes on" in text
    journal = (out / "trace.log").read_bytes()
    assert journal.startswith(before[:before.rfind(b"\n") + 1])  # nothing flushed was lost
    frames = list(can.LogReader(str(out / "trace.log")))
    assert len(frames) >= flushed
    # what it holds is the run's frames without a gap: per message a prefix of the same run's,
    # all cut within the last batch (2 ms: at most 3 frames of a 1 ms message apart)
    got, ref = per_message(frames), per_message(golden_frames)
    for fid, payloads in got.items():
        assert payloads == ref[fid][:len(payloads)], hex(fid)
    one_ms = [len(got[fid]) for fid in got if len(ref[fid]) > 3000]
    assert max(one_ms) - min(one_ms) <= 3, one_ms
    s = json.loads((out / "summary.json").read_text())
    assert s["trace_files"] == ["trace.log", "trace.mf4"] and s["shift_completed"]
    assert [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(out / "trace.mf4"))] == \
        [(m.arbitration_id, bytes(m.data)) for m in frames]
    assert _processes_of(out) == []


@NETNS
def test_ctrl_c_writes_what_ran(tmp_path):
    """SIGINT to the run's process group (a terminal's Ctrl-C) half way through an fd-secoc
    run: exit 130; the trace (log and MF4: its FD frames with their flags), summary.json and
    shift.png are written for what ran; no process is left."""
    out = tmp_path / "run"
    # a run long past its shift (after-shift 60 s: stopped by the signal), so that it lands
    # mid-run even when the recorder's journal lags seconds behind the bus (a busy machine)
    proc = _start(out, "--bus-profile", "fd-secoc", "--trace-format", "log,mf4", "--after-shift", "60", "--max-duration", "120")
    _wait_for_lines(out / "trace.log", 6000, proc)
    os.killpg(proc.pid, signal.SIGINT)
    text = proc.communicate(timeout=300)[0]
    assert proc.returncode == 130, text
    assert "interrupted; processes stopped, trace and results written for what ran" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["trace_files"] == ["trace.log", "trace.mf4"] and s["bus_profile"] == "fd-secoc"
    assert s["duration_s"] > 0.5 and s["loop"]["ticks"] > 500
    assert (out / "shift.png").stat().st_size > 10_000
    log = list(can.LogReader(str(out / "trace.log")))
    mf4 = list(can.LogReader(str(out / "trace.mf4")))
    key = lambda m: (m.timestamp, m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch)  # noqa: E731
    assert [key(m) for m in mf4] == [key(m) for m in log] and len(log) >= 6000
    fd_ids = {m.frame_id for m in get_profile("fd-secoc").database().messages if m.is_fd}
    assert {m.arbitration_id for m in mf4 if m.is_fd and m.bitrate_switch} == fd_ids & {m.arbitration_id for m in mf4}
    assert any(len(m.data) > 8 for m in mf4)
    assert _processes_of(out) == []


def test_bench_rotate_checks_its_parts(tmp_path, capsys):
    """`tcu-hil bench rotate` at 7.2 s instead of an hour: the parts are the unrotated journal."""
    from hil_scripts.cli import main
    assert main(["bench", "rotate", "--hours", "0.002", "--rotate", "1s", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "bench.json").read_text())
    assert r["identical"] and r["parts"] == 8 and r["lines_in_parts"] == r["frames"] > 30000
    assert not (tmp_path / "whole").exists() and not (tmp_path / "rotated").exists()
