"""`tcu-hil monitor` and `tcu-hil run --monitor`.

- The decimating buffer: one row per bucket, each signal's latest value at the bucket's last
  sample; a page's cursor gets only new rows, or all of them once it fell behind.
- The bus view fed the golden lockstep trace: every row's values are the trace's at that
  time, within one frame period of the signal's message; the E2E counters are the review's;
  a bad frame is counted and dropped; rates per second of the run's time are the DBC periods.
- Headless Chromium on the monitor of a running lockstep run: the strip chart changes
  between two screenshots a second apart, the page's values match the run's trace within one
  frame period, a DTC read clicked on the page is the only thing the monitor sent.
- Realtime (tests/realtime.py): four runs, without and with the monitor alternated. A try
  misses when both runs with the monitor are above both runs without it by more than 20 µs
  in the TCU's or the plant's p99 tick time, or when a run with it has timeouts that the runs
  without it have not. Why two of each, not one run against its neighbours: on this host one
  run's p99 differs from the next one's by up to 130 µs with nothing changed (BENCHMARKS.md),
  so a single run against a 20 µs bar judged the host. A monitor that costs the loop more
  than the bar raises both of its runs; the host's noise puts both of them above both others
  in at most one try of six by chance, and by more than 20 µs less often.

Cost: the browser test ~1 lockstep run of ~15-40 s wall (ended by Ctrl-C once the page was
read); the realtime test 4 runs of ~8 s (8 with a retry).
"""
from __future__ import annotations

import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from dbc.netns import netns_command, netns_unavailable_reason
from dbc.profiles import get_profile
from hil_scripts.monitor.buffer import Decimator
from hil_scripts.monitor.listener import BusView
from tests.realtime import Disturbance, loop_misses, retry
from tests.terminal import foreground

DATA = Path(__file__).resolve().parent / "data"
ROOT = Path(__file__).resolve().parents[1]
NETNS = pytest.mark.skipif(netns_unavailable_reason() is not None,
                           reason=f"needs a private network namespace: {netns_unavailable_reason()}")
P99_MARGIN_US = 20.0  # the bar: p99 tick time within 20 µs of the runs without the monitor
ALTERNATION = ("without", "with", "without", "with")


@pytest.fixture(scope="module")
def golden_frames() -> list[can.Message]:
    from hil_scripts.trace.reader import read_trace
    return read_trace(DATA / "golden_lockstep.log.gz").frames


def test_decimator_rows_and_cursor():
    d = Decimator(["a", "b"], bucket_s=0.01, window_s=0.05)
    d.add(0.001, {"a": 1.0})
    d.add(0.004, {"b": 2.0})
    d.add(0.009, {"a": 3.0})
    assert d.made == 0  # the bucket is still open
    d.add(0.012, {"b": 4.0})
    cols, cur, lost = d.since(0)
    assert cols == {"t_s": [0.009], "a": [3.0], "b": [2.0]} and cur == 1 and not lost
    for k in range(2, 12):
        d.add(k * 0.01 + 0.002, {"a": float(k)})
    cols, cur2, lost = d.since(cur)
    assert lost and len(cols["t_s"]) == d.capacity == 5 and cur2 == d.made == 11
    assert cols["t_s"][-1] == pytest.approx(0.102) and cols["a"][-1] == 10.0 and cols["b"][-1] == 4.0
    assert d.since(cur2)[0]["t_s"] == []
    d.restart()
    assert d.since(cur2)[2] and d.since(cur2)[0]["t_s"] == []


def test_decimator_shows_a_gap_not_a_stale_value():
    """A column with a maximum age: once its message's frames stop coming (or the monitor
    lost them), its rows are NaN, not the last value drawn on as if current; the next frame
    brings it back. A column without one keeps its last value."""
    d = Decimator(["speed", "gear"], bucket_s=0.01, window_s=1.0, max_age_s={"speed": 0.015})
    for k in range(50):  # 1 ms frames; the speed's stop from 10 to 34 ms
        t = k * 0.001
        d.add(t, {"gear": 1.0, **({"speed": float(k)} if not 10 <= k < 35 else {})})
    d.add(0.051, {"gear": 2.0})
    cols = d.since(0)[0]
    assert cols["t_s"] == pytest.approx([0.009, 0.019, 0.029, 0.039, 0.049])
    # 10 ms old at 0.019: still its value; 20 ms old at 0.029: a gap; then back
    assert cols["speed"][:2] == [9.0, 9.0] and math.isnan(cols["speed"][2]) and cols["speed"][3:] == [39.0, 49.0]
    assert cols["gear"] == [1.0] * 5
    d.restart()
    d.add(0.001, {"gear": 1.0})
    d.add(0.011, {"gear": 1.0})
    assert math.isnan(d.since(0)[0]["speed"][-1])  # nothing seen since the restart


def check_rows_against_trace(cols: dict, frames: list[can.Message], db, min_rows: int) -> int:
    """Each (time, value) of the page is a value the trace's message carried within one frame
    period of that time (the traces' virtual time is SimTime + 1 µs a frame). Returns the
    values checked."""
    carriers = {s.name: m for m in db.messages for s in m.signals}
    by_msg: dict[str, tuple[np.ndarray, dict]] = {}
    checked = 0
    ts_page = np.asarray(cols["t_s"], dtype=float)
    assert len(ts_page) >= min_rows, len(ts_page)
    for sig, vals in cols.items():
        if sig == "t_s":
            continue
        m = carriers[sig]
        if m.name not in by_msg:
            fs = [f for f in frames if f.arbitration_id == m.frame_id]
            dec = [m.decode(bytes(f.data), decode_choices=False) for f in fs]
            by_msg[m.name] = (np.array([f.timestamp for f in fs]), dec)
        ts, dec = by_msg[m.name]
        period = m.cycle_time / 1000.0
        for t, v in zip(ts_page, vals):
            if v is None or (isinstance(v, float) and math.isnan(v)):
                continue  # no frame of that message yet
            lo, hi = np.searchsorted(ts, t - period - 1e-5), np.searchsorted(ts, t + period + 1e-5)
            near = [float(dec[i][sig]) for i in range(lo, hi)]
            assert any(abs(x - v) <= 1e-9 for x in near), f"{sig} = {v} at {t:.6f} s; trace within {period}: {near}"
            checked += 1
    return checked


def test_bus_view_matches_the_trace(golden_frames):
    prof = get_profile("classic-1m")
    v = BusView(prof)
    t_wall = 0.0
    for i, f in enumerate(golden_frames):
        v.on_message_received(f)
        if i in (5000, 15000):  # two ticks 10000 frames apart: rates over that stretch of SimTime
            t_wall += 1.0
            v.tick(t_wall)
    cols, _, _ = v.buffer.since(0)
    assert check_rows_against_trace(cols, golden_frames, prof.database(), 150) > 2000
    rates = {r["message"]: r for r in v.table}
    for name in ("PLANT_Speeds", "TCU_ValveCmd", "TCU_Debug", "PLANT_Truth", "PLANT_Time"):
        assert rates[name]["period_ms"] == pytest.approx(1.0, abs=0.01) and rates[name]["dbc_period_ms"] == 1
    assert rates["TCU_Status"]["period_ms"] == pytest.approx(10.0, abs=0.2)
    assert all(r["e2e_crc"] == r["e2e_counter"] == r["e2e_timeouts"] == 0 for r in v.table if r["e2e_crc"] is not None)
    assert sum(v.frames.values()) == len(golden_frames)
    e2e = v.codec.counts()["e2e"]
    assert {n: c["valid"] for n, c in e2e.items()} == {"PLANT_Speeds": 3690, "TCU_ValveCmd": 3690, "PLANT_Powertrain": 369}
    # a bad frame is counted and dropped, never a crash
    bad = [can.Message(arbitration_id=0x0A0, data=b"\x00\x01", is_extended_id=False, timestamp=9.0),
           can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False, timestamp=9.0),
           can.Message(arbitration_id=0x0A0, data=b"\xff" * 8, is_extended_id=False, timestamp=9.0)]
    for f in bad:
        v.on_message_received(f)
    c = v.codec.counts()
    assert c["malformed_frames"] == 1 and c["unknown_frames"] == 1 and c["e2e"]["PLANT_Speeds"]["crc_errors"] == 1


# --- the page in a browser ---------------------------------------------------------------------
STRIP_JS = """const m = Bokeh.documents.length && Bokeh.documents[0].get_model_by_name('strip');
if (!m) return null; const o = {}; for (const k in m.data) o[k] = Array.from(m.data[k]); return o;"""
CLICK_JS = """const found = []; const walk = (n) => { found.push(...n.querySelectorAll('button'));
n.querySelectorAll('*').forEach(e => { if (e.shadowRoot) walk(e.shadowRoot); }); }; walk(document);
const b = found.find(b => b.textContent.includes('Read DTCs')); if (b) b.click(); return !!b;"""
MODEL_TEXT_JS = "return Bokeh.documents[0].get_model_by_name(arguments[0]).text;"


def _chart_pixels(png: bytes) -> np.ndarray:
    import matplotlib.image as mpimg
    img = mpimg.imread(io.BytesIO(png), format="png")
    return img[: int(img.shape[0] * 0.55)]  # the strip chart: the page's top half


def _wait(fn, timeout_s: float, what: str):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        got = fn()
        if got:
            return got
        time.sleep(0.2)
    raise AssertionError(f"{what}: not within {timeout_s:g} s")


@NETNS
def test_browser_sees_a_live_run(tmp_path):
    from tests.browser import chromium, need_chromium
    need_chromium()
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "lockstep", "--after-shift", "600",
            "--max-duration", "620", "--out", str(out), "--no-plots", "--monitor", "0", "--monitor-uds"]  # stopped by Ctrl-C
    # tcu-hil run makes its own namespace (as root); the monitor's socket is bound outside it
    proc = subprocess.Popen(foreground(argv), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"monitor at (http://127\.0\.0\.1:\d+/)", line)
        assert m, line
        with chromium() as d:
            d.set_script_timeout(60)
            d.get(m.group(1))
            def rows():
                cols = d.execute_script(STRIP_JS)
                return cols if cols and len(cols["t_s"]) > 40 else None
            _wait(rows, 120, "strip chart data")
            # the test: two screenshots a second apart differ in the chart. A starved
            # browser (a busy machine, software rendering) may miss a redraw: up to three pairs,
            # each miss printed
            misses = []
            for _ in range(3):
                a = _chart_pixels(d.get_screenshot_as_png())
                time.sleep(1.0)
                b = _chart_pixels(d.get_screenshot_as_png())
                changed = float(np.mean(np.any(np.abs(a - b) > 0.02, axis=-1)))
                if changed > 0.001:
                    break
                misses.append(changed)
                print(f"strip chart unchanged in 1 s ({changed:.5f} of its pixels)")
            assert len(misses) < 3, f"strip chart unchanged in 1 s, three times: {misses}"
            cols = d.execute_script(STRIP_JS)
            assert d.execute_script(CLICK_JS)
            dtcs = _wait(lambda: (lambda t: t if "read at" in t or "failed" in t else None)(
                d.execute_script(MODEL_TEXT_JS, "dtcs")), 60, "the DTC read's result")
            assert "read at" in dtcs, dtcs
        os.killpg(proc.pid, signal.SIGINT)  # the run has shown what it must: stop it (Ctrl-C)
        text = proc.communicate(timeout=300)[0]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, text
    frames = list(can.LogReader(str(out / "trace.log")))
    prof = get_profile("classic-1m")
    n = check_rows_against_trace(cols, frames, prof.database(), 40)
    assert n > 500
    stats = json.loads((out / "nodes" / "monitor.json").read_text())
    assert stats["dtc_reads"] == 1 and stats["frames"] > 0
    # the monitor sent nothing but the DTC read: every frame in the trace is the nodes' own,
    # or the read's requests on 0x7E1 (and the TCU's answers on 0x7E9)
    s = json.loads((out / "summary.json").read_text())
    db = prof.database()
    sent_by_nodes = {db.get_message_by_name(name).frame_id for name, r in s["frames"].items()
                     if not name.startswith("_") and r["sent"]}
    others = {f.arbitration_id for f in frames} - sent_by_nodes
    assert others == {0x7E1, 0x7E9}, sorted(map(hex, others))
    for name, r in s["frames"].items():
        if not name.startswith("_") and r["sent"]:
            assert r["in_trace"] == r["sent"], name


# --- realtime: with and without the monitor, alternated ----------------------------------------
def _realtime(out: Path, monitor: bool) -> dict:
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "realtime", "--out", str(out), "--no-netns",
            "--no-plots", *(["--monitor", "0"] if monitor else [])]
    done = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=300)
    if not (out / "summary.json").exists():
        return {"_failed": (done.stdout + done.stderr).strip().splitlines()[-1:]}
    s = json.loads((out / "summary.json").read_text())
    s["_returncode"] = done.returncode
    return s


def timing(s: dict) -> dict:
    lp = s["loop"]
    return {"tcu_p99_us": lp["compute_us"]["p99"], "plant_p99_us": lp["plant"]["compute_us"]["p99"],
            "timeouts": {n: r["timeouts"] for n, r in s["frames"].items() if not n.startswith("_") and r.get("timeouts")}}


def monitor_misses(without: list[dict], with_: list[dict]) -> list[str]:
    """What keeps the runs with the monitor from the bar, against the runs without it between
    them (alternated: the machine's state drifts from minute to minute). The runs without it
    are the yardstick, not under test: their own overruns (the loop's, judged in
    tests/test_hil_run.py) are not the monitor's, and a try is not missed for them."""
    why = []
    for s in without + with_:
        if "_failed" in s:
            return [f"a run failed: {s['_failed']}"]
    for s in with_:
        if s["_returncode"] != 0:
            why.append(f"run with the monitor: shift not completed ({s.get('end_reason')})")
        why += [(Disturbance if isinstance(w, Disturbance) else str)(f"with the monitor: {w}") for w in loop_misses(s)]
    a, b = [timing(s) for s in without], [timing(s) for s in with_]
    for k in ("tcu_p99_us", "plant_p99_us"):
        low_with, high_without = min(t[k] for t in b), max(t[k] for t in a)
        if low_with > high_without + P99_MARGIN_US:
            why.append(f"{k} {', '.join(f'{t[k]:.0f}' for t in b)} with the monitor, all > "
                       f"{high_without:.0f} without + {P99_MARGIN_US:g}")
    for t in b:
        extra = {n: k for n, k in t["timeouts"].items() if k > max(x["timeouts"].get(n, 0) for x in a)}
        if extra:
            why.append(f"timeouts with the monitor that the runs without have not: {extra}")
    return why


@NETNS
@pytest.mark.realtime
def test_monitor_keeps_realtime_timing(request, tmp_path):
    def attempt(i):
        runs = [_realtime(tmp_path / f"{i}_{n}_{k}", k == "with") for n, k in enumerate(ALTERNATION)]
        print(f"\ntry {i}: " + "; ".join(f"{k} {timing(r) if '_failed' not in r else r}"
                                        for k, r in zip(ALTERNATION, runs)))
        by = {k: [r for r, kk in zip(runs, ALTERNATION) if kk == k] for k in ("without", "with")}
        return tmp_path / f"{i}_1_with", monitor_misses(by["without"], by["with"])
    out = retry(request, attempt)
    mon = json.loads((out / "nodes" / "monitor.json").read_text())
    assert mon["frames"] > 10000 and mon["cpu_percent"] is not None


def test_monitor_misses_judges_both_runs_against_both():
    def run(tcu, plant=150.0, timeouts=0):
        loop = {"ticks": 4000, "overruns": 0, "overruns_off_cpu": 0, "compute_us": {"p99": tcu}}
        return {"_returncode": 0, "frames": {"PLANT_Speeds": {"timeouts": timeouts}},
                "loop": {**loop, "plant": {**loop, "compute_us": {"p99": plant}}}}
    without = [run(200), run(210)]
    assert monitor_misses(without, [run(260), run(225)]) == []  # one run high: the host's noise
    assert monitor_misses(without, [run(231), run(240)]) == ["tcu_p99_us 231, 240 with the monitor, all > 210 without + 20"]
    assert monitor_misses(without, [run(200, 190), run(205, 175)])[0].startswith("plant_p99_us 190, 175")
    assert monitor_misses(without, [run(200), run(200, timeouts=2)]) == [
        "timeouts with the monitor that the runs without have not: {'PLANT_Speeds': 2}"]


def test_journal_follower_reads_lines_as_they_are_completed_and_follows_the_parts(tmp_path):
    from hil_scripts.monitor.follow import JournalFollower
    base = tmp_path / "trace.log"
    f = JournalFollower(base)
    assert f.recv(0) is None  # the recorder has not made it yet
    part1, part2 = tmp_path / "trace_0001.log", tmp_path / "trace_0002.log"
    with open(part1, "w") as w:
        w.write("(0.001000) vcan0 100#0102\n(0.002000) vcan0 101#03")
        w.flush()
        got = f.recv(0)
        assert (got.timestamp, got.arbitration_id, bytes(got.data)) == (0.001, 0x100, b"\x01\x02")
        assert f.recv(0) is None  # the second line is not complete yet
        w.write("04\nnot a frame\n")
    with open(part2, "w") as w:
        w.write("(0.003000) vcan0 102#05\n")
    got = [f.recv(0) for _ in range(3)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got[:2]] == [(0x101, b"\x03\x04"), (0x102, b"\x05")]
    assert got[2] is None and f.damage.bad_lines == 1 and f.part == 2
    f.shutdown()


def test_fast_line_parser_reads_what_python_can_reads():
    import gzip

    from hil_scripts.monitor.follow import data_frame
    lines = gzip.open(DATA / "golden_lockstep.log.gz", "rb").read().splitlines()[:3000]
    lines += [b"(1.000000) vcan0 123#0102 T", b"(1.5) 0 7FF#", b"(2.0) can1 7E0#0011223344556677 R",
              b"(2.5) vcan0 12345678#01", b"(3.0) vcan0 123##10102", b"(3.5) vcan0 123#R", b"(4.0) vcan0 123#0G",
              b"(nan) vcan0 123#01", b"(5.0) vcan0 123#010", b"garbage", b"(6.0) vcan0 123#01 X"]
    fields = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
              "is_rx", "bitrate_switch", "error_state_indicator", "dlc", "data", "channel")
    fast = 0
    for line in lines:
        got = data_frame(line)
        if got is None:
            continue  # python-can's own parser takes it (JournalFollower)
        fast += 1
        ref = list(can.CanutilsLogReader(io.StringIO(line.decode())))
        assert len(ref) == 1, line
        assert all(getattr(got, k) == getattr(ref[0], k) for k in fields), (line, got, ref[0])
    assert fast == 3002  # the journal's 3000 lines, the T and R lines; none of the odd ones
