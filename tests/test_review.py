"""`tcu-hil review`: a golden lockstep trace (tests/data, made by hil_scripts/tools/make_golden.sh)
reviewed from the trace alone reproduces the run's own summary.json; the same trace as ASC
(can-utils log2asc, python-can's ASCWriter) and BLF gives the same figures; two runs in one
trace are two shifts; damaged traces are reviewed as far as they go; bad input is one line."""
from __future__ import annotations

import gzip
import json
import shutil
import subprocess
from pathlib import Path

import can
import pytest

from hil_scripts.cli import main
from hil_scripts.results.review import review

DATA = Path(__file__).resolve().parent / "data"
GOLDEN = DATA / "golden_lockstep.log.gz"
RUN_SUMMARY = json.loads((DATA / "golden_lockstep_summary.json").read_text())
TIMES = ("shift_start_s", "shift_end_s", "inertia_start_s", "lockup_s", "inertia_phase_s")


@pytest.fixture(scope="module")
def golden_log(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("golden") / "golden.log"
    p.write_bytes(gzip.decompress(GOLDEN.read_bytes()))
    return p


@pytest.fixture(scope="module")
def golden_review(tmp_path_factory):
    out = tmp_path_factory.mktemp("review")
    summary, rec = review(GOLDEN, out)
    return out, summary, rec


def assert_same_figures(a: dict, b: dict, *, err_tol=0.1, time_tol=0.002):
    assert a["shift_completed"] == b["shift_completed"]
    for k in TIMES:
        assert abs(a[k] - b[k]) <= time_tol + 1e-9, (k, a[k], b[k])
    for k in ("max_abs_slip_error_rad_s", "rms_slip_error_rad_s"):
        assert abs(a[k] - b[k]) <= err_tol, (k, a[k], b[k])
    assert abs(a["max_abs_pressure_est_error_kpa"] - b["max_abs_pressure_est_error_kpa"]) <= 1.0
    assert abs(a["lockup_jerk_max_m_s3"] - b["lockup_jerk_max_m_s3"]) <= 0.5


def test_review_reproduces_run_summary(golden_review):
    out, s, _ = golden_review
    assert s["mode"] == "review" and s["controller"] == "ofb-int"
    assert s["n_shifts"] == RUN_SUMMARY["n_shifts"] == 1
    assert_same_figures(s["shifts"][0], RUN_SUMMARY["shifts"][0])
    assert abs(s["duration_s"] - RUN_SUMMARY["duration_s"]) <= 0.002
    # friction energy: nominal clutch model at the true pressure, vs the plant's own (mismatched)
    # clutch: same order, not equal (the plant's mu is 0.95x, its spring 1.2x the nominal)
    e_run, e_rev = RUN_SUMMARY["shifts"][0]["clutch_b_energy_kj"], s["clutch_b_energy_kj"]
    assert 0.8 * e_run < e_rev < 1.25 * e_run
    phases = [p["phase"] for p in s["shifts"][0]["phases"]]
    assert phases == ["fill", "torque", "inertia", "lockup"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["shifts"][0]["inertia_phase_s"] == s["shifts"][0]["inertia_phase_s"]
    report = (out / "report.md").read_text()
    assert "![shift 1](shift_1.png)" in report and (out / "shift_1.png").stat().st_size > 10_000
    assert "clutch-B" in report and "nominal" in report


def test_review_statistics(golden_review):
    _, s, _ = golden_review
    frames = {n: r for n, r in RUN_SUMMARY["frames"].items() if not n.startswith("_")}
    for name, row in frames.items():
        assert s["messages"][name]["frames"] == row["in_trace"], name
    sp = s["messages"]["PLANT_Speeds"]
    assert abs(sp["mean_period_ms"] - 1.0) < 0.01 and sp["gaps"] == 0 and sp["jitter_ms"] < 0.01
    assert abs(s["messages"]["TCU_Status"]["mean_period_ms"] - 10.0) < 0.01
    for name, e in s["e2e"].items():
        assert e["crc_errors"] == e["counter_errors"] == e["timeouts"] == 0, name
        assert e["valid"] == e["received"] > 0
    assert all(v["frames_set"] == 0 for k, v in s["fault_flags"].items() if isinstance(v, dict))
    assert s["faults"] == []  # the same list as a run's summary: nothing seen in a clean trace
    bl = s["bus_load"]
    # every frame of the DBC each period: the whole-set figure of `tcu-hil busload` (132 %)
    assert 1.25 < bl["mean_load_500k"] < 1.40 and len(bl["per_second"]) == 3
    assert not s["trace"]["damage"]["damaged"]


def _write_with(writer_cls, frames, path):
    w = writer_cls(str(path))
    for m in frames:
        w.on_message_received(m)
    w.stop()
    return path


@pytest.mark.parametrize("how", ["log2asc", "ASCWriter", "BLFWriter"])
def test_other_formats_same_figures(how, golden_log, golden_review, tmp_path):
    if how == "log2asc":
        if shutil.which("log2asc") is None:
            pytest.skip("can-utils' log2asc not installed (apt-get install can-utils); ASCWriter case covers ASC")
        path = tmp_path / "golden.asc"
        subprocess.run(["log2asc", "-I", str(golden_log), "-O", str(path), "vcan0"], check=True, timeout=60)
    else:
        frames = list(can.LogReader(str(golden_log)))
        path = _write_with(getattr(can, how), frames, tmp_path / ("golden.asc" if how == "ASCWriter" else "golden.blf"))
    s, _ = review(path, tmp_path / "out", plots=False)
    ref = golden_review[1]
    assert s["trace"]["frames"] == ref["trace"]["frames"]
    assert s["n_shifts"] == 1
    assert_same_figures(s["shifts"][0], ref["shifts"][0], err_tol=1e-6, time_tol=1e-9)
    assert s["e2e"] == ref["e2e"]


def _shifted_lines(path: Path, dt: float) -> list[str]:
    out = []
    for line in path.read_text().splitlines():
        ts, rest = line.split(" ", 1)
        out.append(f"({float(ts[1:-1]) + dt:.6f}) {rest}")
    return out


def test_two_runs_in_one_trace_are_two_shifts(golden_log, golden_review, tmp_path):
    lines = golden_log.read_text().splitlines()
    span = float(lines[-1].split()[0][1:-1])
    both = tmp_path / "two.log"
    both.write_text("\n".join(lines + _shifted_lines(golden_log, span + 0.5)) + "\n")
    s, _ = review(both, tmp_path / "out", plots=True)
    assert s["n_shifts"] == 2 and len(s["trace"]["plant_restarts_s"]) == 1
    one = golden_review[1]["shifts"][0]
    for sh in s["shifts"]:
        for k in ("max_abs_slip_error_rad_s", "rms_slip_error_rad_s", "inertia_phase_s"):
            assert abs(sh[k] - one[k]) < 1e-6, k
    second = s["shifts"][1]
    assert abs(second["shift_start_s"] - one["shift_start_s"] - s["shifts"][0]["shift_start_s"]
               - (golden_review[1]["duration_s"] + 0.001 - one["shift_start_s"])) < 0.01
    report = (tmp_path / "out" / "report.md").read_text()
    assert "### Shift 1" in report and "### Shift 2" in report
    assert (tmp_path / "out" / "shift_2.png").exists()
    # the restart shows as counter jumps at the receiver side: reported, not hidden
    assert s["e2e"]["PLANT_Speeds"]["counter_errors"] <= 1


def test_damaged_trace_reviewed_as_far_as_it_goes(golden_log, golden_review, tmp_path):
    lines = golden_log.read_text().splitlines()
    bad = list(lines[:1000])
    bad.insert(500, "garbage that is no candump line")
    bad.insert(600, "(0.100000) vcan0 0A0#ZZ00102710276D37 R")   # bad hex
    bad.insert(700, "(0.110000) vcan0 0A0#EF0010271027 6D37 R")  # broken field
    bad.insert(800, "(0.120000) vcan0 0A0#EF001")                 # odd hex digits
    bad += lines[1000:1100] + lines[1110:]                         # 10 frames lost (2 ms of traffic)
    text = "\n".join(bad)
    cut = text[: len(text) - 12]                                   # cut mid-line, no newline
    path = tmp_path / "damaged.log"
    path.write_text(cut)
    s, _ = review(path, tmp_path / "out", plots=False)
    d = s["trace"]["damage"]
    assert d["damaged"] and d["truncated_last_line"]
    # 4 inserted; the cut last line is bad or a frame too short for its message (malformed)
    assert d["bad_lines"] == 5 or (d["bad_lines"] == 4 and s["trace"]["malformed_frames"] == 1), d
    assert [e["line"] for e in d["bad_line_examples"][:4]] == [501, 601, 701, 801]
    assert s["n_shifts"] == 1
    assert_same_figures(s["shifts"][0], golden_review[1]["shifts"][0])
    assert s["messages"]["PLANT_Speeds"]["frames"] < golden_review[1]["messages"]["PLANT_Speeds"]["frames"]
    # the lost frames: counter jumps on the protected messages that lost frames
    assert s["e2e"]["PLANT_Speeds"]["counter_errors"] >= 1
    report = (tmp_path / "out" / "report.md").read_text()
    assert "Damaged trace" in report and "| 501 |" in report


def test_garbage_in_binary_format_is_kept_as_far_as_read(golden_log, tmp_path):
    frames = list(can.LogReader(str(golden_log)))[:6000]
    blf = _write_with(can.BLFWriter, frames, tmp_path / "t.blf")
    data = blf.read_bytes()
    blf.write_bytes(data[: len(data) // 2] + b"\x00garbage" * 50)
    s, _ = review(blf, tmp_path / "out", plots=False)
    # the frames before the cut are kept, and the reader's error is reported, not raised
    assert 1000 < s["trace"]["frames"] < 6000
    assert s["trace"]["damage"]["damaged"] and "after frame" in s["trace"]["damage"]["reader_error"]


def test_trace_without_plant_time_uses_speeds_frames(golden_log, tmp_path):
    path = tmp_path / "notime.log"
    path.write_text("\n".join(ln for ln in golden_log.read_text().splitlines() if " 5B1#" not in ln) + "\n")
    s, _ = review(path, tmp_path / "out", plots=False)
    assert s["trace"]["timebase"] == "PLANT_Speeds frames"
    assert s["n_shifts"] == 1 and abs(s["inertia_phase_s"] - RUN_SUMMARY["shifts"][0]["inertia_phase_s"]) < 0.003


@pytest.mark.parametrize("content,suffix,expect", [
    (None, ".log", "no such file"),
    ("hello\nthis is not a trace\n", ".log", "not a candump -L trace"),
    ("", ".log", "empty file"),
    ("x", ".xyz", "unknown trace format"),
])
def test_bad_input_one_line(content, suffix, expect, tmp_path, capsys):
    path = tmp_path / f"t{suffix}"
    if content is not None:
        path.write_text(content)
    rc = main(["review", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and expect in err[0] and "Traceback" not in err[0], err
    if content is None:
        with pytest.raises(ValueError):
            main(["--debug", "review", str(path), "--out", str(tmp_path / "o")])


def test_a_bad_cycle_is_one_line_and_a_cycle_the_trace_does_not_reach_is_not_completed(golden_log, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_kmh\n0,0\n1,-5\n")
    rc = main(["review", str(golden_log), "--out", str(tmp_path / "o"), "--cycle", str(bad)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "line 3: expected speed_kmh a number in [0, 250], got '-5'" in err[0], err
    # the golden trace is a 4 s drive-away: the urban cycle's 116 s are not reached, exit code 1
    rc = main(["review", str(golden_log), "--out", str(tmp_path / "u"), "--cycle", "urban", "--no-plots"])
    cy = json.loads((tmp_path / "u" / "summary.json").read_text())["cycle"]
    assert rc == 1 and cy["name"] == "urban" and not cy["completed"] and cy["gear_changes_by_type"] == {"none": 1}
