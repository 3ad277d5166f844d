"""`tcu-hil run --cycle`: the plant process drives a drive cycle with its driver model as the
driver node, the TCU takes the pedal from DRIVER_Demand and shifts on its schedule, and the
run lasts the cycle (lockstep, processes over udp_multicast in a private network namespace).
The figures go into summary.json's ``cycle`` (docs/summary.md), and the trace replays to the
very commands."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dbc.netns import netns_command, netns_unavailable_reason
from tests import summary_schema

pytestmark = pytest.mark.skipif(netns_unavailable_reason() is not None,
                                reason=f"needs a private network namespace: {netns_unavailable_reason()}")
ROOT = Path(__file__).resolve().parents[1]
# a launch to 30 km/h up a 2 deg slope, a cruise, a braked stop on the level and 2 s at rest
# (the coast downshift comes at 8 km/h, 0.9 s before the stop, and has the time to end): 18 s
SHORT = "# a test cycle\ntime_s,speed_kmh,grade_deg\n0,0,2\n2,0,2\n9,30,2\n11,30,0\n13,30,0\n16,0,0\n18,0,0\n"


def run(tmp_path, *extra, timeout=300):
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "lockstep", "--no-netns", *extra]
    return subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.long
def test_the_urban_cycle_in_lockstep_has_every_shift_type_within_its_bounds(tmp_path):
    """The shipped urban cycle (116 s) through the product, as the issue asks of it: it runs
    to its end, every shift completes, at least one of each of the four types, no hunting,
    the speed trace within 2 km/h RMS, the power-on upshifts within 5 rad/s of max slip error
    and the other types within 10 (measured: power-on up 3.8, power-off up 3.1, coast down
    2.2, power-on down 9.0 rad/s)."""
    out = tmp_path / "urban"
    done = run(tmp_path, "--cycle", "urban", "--out", str(out), "--no-plots", timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    s = json.loads((out / "summary.json").read_text())
    cy = s["cycle"]
    assert cy["completed"] and cy["all_shifts_completed"] and cy["hunting_events"] == 0
    assert cy["speed_error_kmh"]["rms"] < 2.0, cy["speed_error_kmh"]
    kinds = {"power_on_up", "power_off_up", "coast_down", "power_on_down"}
    assert set(cy["by_type"]) == kinds, cy["by_type"]
    for kind, row in cy["by_type"].items():
        assert row["n"] == row["completed"] >= 1, (kind, row)
        bound = 5.0 if kind == "power_on_up" else 10.0
        assert row["max_abs_slip_error_rad_s"] < bound, (kind, row)


def test_a_short_cycle_in_lockstep_runs_to_its_end_and_replays_identically(tmp_path):
    cycle = tmp_path / "short.csv"
    cycle.write_text(SHORT)
    out = tmp_path / "run"
    done = run(tmp_path, "--cycle", str(cycle), "--out", str(out), "--plots", "all")
    assert done.returncode == 0, done.stdout + done.stderr
    s = json.loads((out / "summary.json").read_text())
    summary_schema.check(s, "run")
    cy = s["cycle"]
    assert cy["completed"] and cy["all_shifts_completed"] and s["end_reason"] == "max duration"
    assert cy["name"] == "short" and cy["duration_s"] == 18.0
    # the driver model on this trace (tests/test_drive_cycle.py tunes nothing here): within 2 km/h
    assert cy["speed_error_kmh"]["rms"] < 2.0 and cy["speed_error_kmh"]["max"] < 4.0, cy
    # up on the launch, down near standstill in the braked stop
    assert cy["gear_changes_by_type"] == {"power_on_up": 1, "coast_down": 1} and cy["hunting_events"] == 0
    assert cy["downshifts_held"] == 0 and s["n_shifts"] == 2
    up, down = s["shifts"]
    assert (up["type"], up["from_gear"], up["to_gear"]) == ("power_on_up", 1, 2)
    assert (down["type"], down["from_gear"], down["to_gear"]) == ("coast_down", 2, 1)
    assert cy["by_type"]["coast_down"]["n"] == cy["by_type"]["coast_down"]["completed"] == 1
    assert cy["by_type"]["coast_down"]["max_abs_slip_error_rad_s"] < 10.0  # the issue's bound, other types'
    assert cy["by_type"]["power_on_up"]["max_abs_slip_error_rad_s"] < 5.0  # and the power-on upshift's
    # the overview and a detail figure per shift (--plots all), listed and written
    assert s["figures"] == ["cycle.png", "shift_001_power_on_up.png", "shift_002_coast_down.png"]
    assert all((out / f).stat().st_size > 20_000 for f in s["figures"])
    assert sum(cy["time_in_gear_s"].values()) == pytest.approx(18.0, abs=0.01)
    assert cy["driven_km"] == pytest.approx(cy["distance_km"], rel=0.05)
    assert "cycle short" in done.stdout and s["frames"]["DRIVER_Demand"]["timeouts"] == 0
    assert s["frames"]["DRIVER_Demand"]["received"] >= 1790  # every 10 ms for 18 s, at the TCU
    from dbc import load_database
    from hil_scripts.trace.reader import read_trace
    from hil_scripts.trace.replay import replay
    from tcu.calibration import load_calibration
    from tcu.phases import ControllerKind
    res = replay(read_trace(out / "trace.log"), load_calibration(), ControllerKind.OFB_INT, load_database()).report()
    assert res["identical"], res["first_divergence_by_signal_s"]
    assert res["valve_cmd_frames_identical"] == res["valve_cmd_frames_compared"] > 15000
    # the review of its trace, given the cycle, finds the run's cycle figures (the trace has the
    # vehicle's speed at 0.005 m/s, the pedal and the TCU's status at 10 ms: tolerances below)
    from hil_scripts.results.review import review
    from plant_emulator.cycle import load_cycle
    rev, _ = review(out / "trace.log", tmp_path / "review", cycle=load_cycle(cycle))
    summary_schema.check(rev, "review")
    rc = rev["cycle"]
    for k in ("name", "duration_s", "distance_km", "completed", "all_shifts_completed", "gear_changes",
              "gear_changes_by_type", "hunting_events", "downshifts_held"):
        assert rc[k] == cy[k], (k, rc[k], cy[k])
    for k in ("rms", "max"):  # a step of the speed signal and of the step the maximum falls on
        assert rc["speed_error_kmh"][k] == pytest.approx(cy["speed_error_kmh"][k], abs=0.03), k
    assert rc["driven_km"] == pytest.approx(cy["driven_km"], abs=0.001)
    assert rc["time_in_gear_s"].keys() == cy["time_in_gear_s"].keys()
    for g, v in cy["time_in_gear_s"].items():  # the status frame's 10 ms, twice at most
        assert rc["time_in_gear_s"][g] == pytest.approx(v, abs=0.03), g
    for kind, row in cy["by_type"].items():
        assert (rc["by_type"][kind]["n"], rc["by_type"][kind]["completed"]) == (row["n"], row["completed"])
        assert rc["by_type"][kind]["max_abs_slip_error_rad_s"] == pytest.approx(row["max_abs_slip_error_rad_s"], abs=0.02)
    assert rev["figures"][0] == "cycle.png" and (tmp_path / "review" / "cycle.png").stat().st_size > 20_000


def test_a_bad_cycle_file_is_one_line_before_any_node_starts(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_kmh\n0,0\n1,-5\n")
    done = run(tmp_path, "--cycle", str(bad), "--out", str(tmp_path / "out"), "--no-plots")
    assert done.returncode == 2
    assert done.stderr.strip() == (f"tcu-hil run: error: drive cycle {bad} line 3: expected speed_kmh a number in "
                                   "[0, 250], got '-5'"), done.stderr
    assert not (tmp_path / "out").exists()


def _shift_rows(s):
    return [(sh["type"], sh["from_gear"], sh["to_gear"]) for sh in s["shifts"]]


@pytest.mark.realtime
@pytest.mark.long
def test_the_short_cycle_in_realtime_makes_the_lockstep_shifts(request, tmp_path):
    """The same cycle free-running at 1 ms: the same shifts (type and gears, in order) as in
    lockstep, each with its max slip error within 1 rad/s of lockstep's, no timeout, the loop
    within its overrun budget (tests/realtime.py: retried, each miss reported)."""
    from tests.realtime import loop_misses, retry
    cycle = tmp_path / "short.csv"
    cycle.write_text(SHORT)
    done = run(tmp_path, "--cycle", str(cycle), "--out", str(tmp_path / "lockstep"), "--no-plots")
    assert done.returncode == 0, done.stdout + done.stderr
    ref = json.loads((tmp_path / "lockstep" / "summary.json").read_text())

    def attempt(i):
        out = tmp_path / f"try{i}"
        argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "realtime", "--no-netns", "--no-plots",
                "--cycle", str(cycle), "--out", str(out)]
        d = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=300)
        if not (out / "summary.json").exists():
            return None, [f"run failed ({d.returncode}): {(d.stderr.strip().splitlines() or ['no output'])[-1]}"]
        s = json.loads((out / "summary.json").read_text())
        why = [] if d.returncode == 0 else [f"exit {d.returncode}: cycle {s.get('cycle')}"]
        if _shift_rows(s) != _shift_rows(ref):
            why.append(f"shifts {_shift_rows(s)}, lockstep {_shift_rows(ref)}")
        else:
            for a, b in zip(s["shifts"], ref["shifts"]):
                if abs(a["max_abs_slip_error_rad_s"] - b["max_abs_slip_error_rad_s"]) > 1.0:
                    why.append(f"{a['type']} max slip error {a['max_abs_slip_error_rad_s']:.2f}, lockstep "
                               f"{b['max_abs_slip_error_rad_s']:.2f} rad/s")
        timeouts = {n: r["timeouts"] for n, r in s["frames"].items() if not n.startswith("_") and r.get("timeouts")}
        if timeouts:
            why.append(f"timeouts {timeouts}")
        return s, why + loop_misses(s)
    s = retry(request, attempt)
    print("\nrealtime short cycle: " + ", ".join(
        f"{a['type']} {a['max_abs_slip_error_rad_s']:.2f} (lockstep {b['max_abs_slip_error_rad_s']:.2f})"
        for a, b in zip(s["shifts"], ref["shifts"])) + " rad/s")
    summary_schema.check(s, "run")
    assert s["cycle"]["completed"] and s["cycle"]["speed_error_kmh"]["rms"] < 2.0
