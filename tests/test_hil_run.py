"""End to end: `tcu-hil run` (plant, TCU and recorder processes over udp_multicast) in both
modes, inside a private network namespace (`tcu-hil run` creates one as root; forced here
with --no-netns under netns_command so the test does not depend on that choice).

Realtime runs are held to what a bench needs: the shift completes with no timeout at all,
no fault in the trace, the loop's own overruns within tests.realtime.OVERRUN_BUDGET, and it
tracks within 0.5 rad/s of lockstep. The machine is shared (the VM host pauses it now and
then), so a realtime test may miss and is tried again: a second miss in runs the host did not
disturb fails it, and so do five disturbed ones (tests/realtime.py, whose tries the session's
end lists). Loop timing itself is a benchmark (`tcu-hil bench
loop`).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from dbc import DBC_PATH
from dbc.netns import netns_command, netns_unavailable_reason
from plant_emulator import load_scenario
from tcu.calibration import load_calibration
from hil_scripts.sim.closed_loop import simulate
from hil_scripts.results.metrics import summarize
from tests import summary_schema
from tests.test_golden import lockstep_figure
from tests.realtime import loop_misses, retry

pytestmark = pytest.mark.skipif(netns_unavailable_reason() is not None,
                                reason=f"needs a private network namespace: {netns_unavailable_reason()}")
ROOT = Path(__file__).resolve().parents[1]
# Lockstep against the offline closed loop: the same code, but the TCU receives the DBC's
# quantized signals (0.05 rad/s, 1 kPa, 0.5 mA per bit). Measured with the golden figures
# (tests/data/golden_lockstep_figures.json against golden_compare.json): 0.0007 to 0.0048
# rad/s over the ten lockstep runs (every profile gives the same figures).
LOCKSTEP_VS_OFFLINE_RAD_S = 0.01


def hil_run(out: Path, *, mode: str, scenario="nominal", controller="ofb-int", extra=(), check=True) -> dict:
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--scenario", scenario, "--controller", controller,
            "--mode", mode, "--out", str(out), "--no-netns", "--no-plots", *extra]
    done = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=150)
    if check:
        assert done.returncode == 0, f"run failed ({done.returncode}):\n{done.stdout}\n{done.stderr}"
    if not (out / "summary.json").exists():  # a node failed or the run timed out: no results
        return {"_returncode": done.returncode, "_failed": (done.stderr.strip().splitlines() or ["no output"])[-1]}
    summary = json.loads((out / "summary.json").read_text())
    summary["_returncode"] = done.returncode
    return summary


def offline_error(scenario, controller) -> float:
    rec = simulate(load_scenario(scenario), load_calibration(), controller)
    return summarize(rec)["max_abs_slip_error_rad_s"]


def payloads(trace: Path) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(trace))]


def node_record(out: Path, node: str) -> dict:
    """A node's own per-step log of a run (nodes/tcu.npz, nodes/plant.npz)."""
    with np.load(out / "nodes" / f"{node}.npz") as z:
        return {k: z[k] for k in z.files}


def per_message(frames: list[tuple[int, bytes]]) -> dict[int, list[bytes]]:
    """Each message's payloads in order. Lockstep fixes what every node sends, step by
    step; how two nodes' frames interleave in the recorder's socket is up to the kernel
    (a VM pause can let the plant's next PLANT_Time overtake the TCU's TCU_Debug)."""
    out: dict[int, list[bytes]] = {}
    for i, d in frames:
        out.setdefault(i, []).append(d)
    return out


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("lockstep")
    return [(base / f"run{i}", hil_run(base / f"run{i}", mode="lockstep")) for i in (1, 2)]


def _check_frames(summary, out: Path):
    frames = {n: r for n, r in summary["frames"].items() if not n.startswith("_")}
    assert frames, "no frame counters"
    ids = {}
    for m in can.LogReader(str(out / "trace.log")):
        ids[m.arbitration_id] = ids.get(m.arbitration_id, 0) + 1
    from dbc import load_database
    db = load_database()
    for name, row in frames.items():
        assert row["e2e_rejected"] == 0, (name, row)
        assert row["in_trace"] == row["sent"], f"{name}: sent {row['sent']}, in trace {row['in_trace']}"
        assert ids.get(db.get_message_by_name(name).frame_id, 0) == row["sent"], name


def test_lockstep_reproduces_offline(lockstep_runs):
    out, s = lockstep_runs[0]
    assert s["mode"] == "lockstep" and s["shift_completed"]
    ref = offline_error("nominal", "ofb-int")
    # the same run up to the DBC's quantization of the signals the TCU receives; exactly the golden figure
    assert abs(s["max_abs_slip_error_rad_s"] - ref) <= LOCKSTEP_VS_OFFLINE_RAD_S, (s["max_abs_slip_error_rad_s"], ref)
    assert s["max_abs_slip_error_rad_s"] == pytest.approx(lockstep_figure("classic-1m", "nominal"), rel=0, abs=1e-9)
    _check_frames(s, out)
    assert s["loop"]["ticks"] > 1000 and "compute_us" in s["loop"]
    assert s["loop"]["realtime_factor"] > 0  # simulated s per wall s of stepping (BENCHMARKS.md)
    summary_schema.check({k: v for k, v in s.items() if k != "_returncode"}, "run")  # docs/summary.md


def test_run_folder_holds_outputs_only(lockstep_runs, tmp_path):
    """The user's folder gets the trace, the summary (and the plots) and the nodes' own
    records under nodes/; the launcher's internals (go, ready, pid files) are elsewhere and
    gone, and what an earlier run left is cleared first."""
    out, _ = lockstep_runs[0]
    # dtc_memory.json: the TCU's fault memory, kept from run to run (docs/diagnostics.md)
    assert {p.name for p in out.iterdir()} == {"trace.log", "summary.json", "nodes", "dtc_memory.json"}
    assert {p.name for p in (out / "nodes").iterdir()} == {
        "tcu.npz", "tcu.json", "tcu.log", "plant.npz", "plant.json", "plant.log", "recorder.json", "recorder.log"}
    stale = tmp_path / "stale"
    stale.mkdir()
    for name in ("shift.png", ".go", "tcu.pid", "plant.log", "summary.json"):
        (stale / name).write_text("from an earlier run\n")
    hil_run(stale, mode="lockstep", extra=("--after-shift", "0.05", "--max-duration", "4"))
    assert {p.name for p in stale.iterdir()} == {"trace.log", "summary.json", "nodes", "dtc_memory.json"}
    s2 = hil_run(stale, mode="lockstep", extra=("--after-shift", "0.05", "--max-duration", "4"))
    assert s2["diagnostics"]["operation_cycle"] == 2 and s2["diagnostics"]["loaded_from_nvm"]


def test_two_lockstep_runs_identical_payloads(lockstep_runs):
    (a, _), (b, _) = lockstep_runs
    pa, pb = payloads(a / "trace.log"), payloads(b / "trace.log")
    assert len(pa) > 10000
    assert per_message(pa) == per_message(pb)


def test_lockstep_sf_heavy_vs_offline(tmp_path):
    s = hil_run(tmp_path, mode="lockstep", scenario="heavy", controller="sf")
    ref = offline_error("heavy", "sf")
    assert s["shift_completed"]
    assert s["max_abs_slip_error_rad_s"] == pytest.approx(lockstep_figure("classic-1m", "heavy", "sf"), rel=0, abs=1e-9)
    assert abs(s["max_abs_slip_error_rad_s"] - ref) <= LOCKSTEP_VS_OFFLINE_RAD_S, (s["max_abs_slip_error_rad_s"], ref)


def test_trace_readable_by_tools(lockstep_runs):
    out, _ = lockstep_runs[0]
    trace = out / "trace.log"
    msgs = list(can.LogReader(str(trace)))
    ts = np.array([m.timestamp for m in msgs])
    assert np.all(np.diff(ts) >= 0)  # virtual time, monotonic
    cantools = Path(sys.executable).with_name("cantools")
    cmd = [str(cantools)] if cantools.exists() else [sys.executable, "-m", "cantools"]
    dec = subprocess.run([*cmd, "decode", str(DBC_PATH)], stdin=trace.open(), capture_output=True, text=True,
                         timeout=120)
    assert dec.returncode == 0, dec.stderr
    assert "PLANT_Speeds(" in dec.stdout and "TCU_ValveCmd(" in dec.stdout and "Unknown" not in dec.stdout
    if shutil.which("log2asc") is None:
        pytest.skip("can-utils log2asc not installed (apt-get install can-utils)")
    asc = subprocess.run(["log2asc", "-I", str(trace), "vcan0"], capture_output=True, text=True, timeout=60)
    assert asc.returncode == 0, asc.stderr
    assert sum(1 for ln in asc.stdout.splitlines() if " Rx " in ln) == len(msgs)


def realtime_misses(s: dict, ref: float) -> list[str]:
    """What keeps a realtime run from the bench's bar (empty: it meets it)."""
    if "_failed" in s:
        return [f"run failed (exit {s['_returncode']}): {s['_failed']}"]
    why = []
    if s["_returncode"] != 0 or not s["shift_completed"]:
        why.append(f"shift not completed (exit {s['_returncode']}, {s.get('end_reason')})")
    timeouts = {n: r["timeouts"] for n, r in s["frames"].items() if not n.startswith("_") and r.get("timeouts")}
    if timeouts:
        why.append(f"timeouts {timeouts}")
    seen = [f"{f['kind']} {f['message']}" for f in s.get("faults", [])]
    if seen:
        why.append(f"faults in the trace: {seen[:5]}")
    err = s.get("max_abs_slip_error_rad_s")
    if err is None or err > ref + 0.5:
        why.append(f"max slip error {err} rad/s > lockstep {ref:.2f} + 0.5")
    return why + loop_misses(s)


@pytest.mark.realtime
@pytest.mark.parametrize("scenario", ["nominal", "heavy", "light"])
def test_realtime_completes_shift(request, tmp_path, scenario):
    # lockstep reproduces the offline run to the DBC's quantization (test above): its figure
    ref = offline_error(scenario, "ofb-int")

    def attempt(i):
        s = hil_run(tmp_path / f"try{i}", mode="realtime", scenario=scenario, check=False)
        return (s, tmp_path / f"try{i}"), realtime_misses(s, ref)
    s, out = retry(request, attempt)
    print(f"\nrealtime {scenario}: max error {s['max_abs_slip_error_rad_s']:.2f} (lockstep {ref:.2f}) rad/s")
    summary_schema.check({k: v for k, v in s.items() if k != "_returncode"}, "run")
    assert s["mode"] == "realtime"
    _check_frames(s, out)
    lp = s["loop"]
    assert lp["ticks"] > 1000 and lp["wake_lateness_us"]["p50"] is not None
    # the codec's share is reported (not added to busy); no SecOC part in classic-1m
    assert set(lp["breakdown_us"]) == {"rx", "logic", "tx", "log", "idle", "busy", "codec"}
    assert set(lp["plant"]["breakdown_us"]) == {"rx", "model", "tx", "log", "idle", "busy", "codec"}
