"""Issue 24: one late, lost or doubled frame in lockstep, anywhere in the run.

A single PLANT_Speeds frame held on the wire used to put the TCU one step behind for the
rest of the run (heavy: 6.309 rad/s instead of 4.927 after a 1 ms delay at 1.0 s). The walk
below puts one fault of each kind at every 100 ms of the run and every 5 ms through the
inertia phase, for each scenario:

* ``1 ms late``: one frame held 1 ms, so it arrives together with the next
  (`delay:MSG:1ms@T+1ms`; the issue's `delay:MSG:2ms@T+1ms` is the same on the wire, the
  held frame drains at the window's end);
* ``2 ms late``: one frame held 2 ms, its follower 1 ms, the three arrive together
  (`delay:MSG:2ms@T+2ms`);
* ``lost``: one frame dropped (`drop:MSG:1@T+1ms`; E2E then also drops the next one, a
  counter jump).

What each run must show:
* from two periods after the fault on, every TCU step uses the plant's sample of its own
  step, and the plant applies the command of the TCU's step before (the undisturbed timing);
* away from the shift the max slip error equals the undisturbed one to 1e-9; so it does in
  the fill, torque and lock-up phases for PLANT_Speeds; a command the plant gets late there
  acts late (within 0.3 rad/s);
* a fault that touches the inertia phase moves the max slip error by at most 0.3 rad/s,
  except a command lost or late at the inertia phase's first sample (test below).

The suite's walk puts the faults every 15 ms through the inertia phase; the walk of every
5 ms (``-m long``, which .ci/run runs after the README's test command) is the issue's, and
costs three times as much CPU.

The runs go through tests/lockstep_rig.py: the TCU node and the plant's lockstep handshake in
one process, each fault run forked from the undisturbed run just before its fault and ended
when it is back in the undisturbed state bit for bit (or its inertia phase is over).
``test_rig_is_the_lockstep_run`` checks the rig against `tcu-hil run --mode lockstep`.
The file takes about 2 min of CPU (364 s wall at load average 5-10 on the shared 2-core VM;
the three walks 33-107 s each, the one `tcu-hil run` 55-86 s).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dbc.codec import Codec
from dbc.messages import SAMPLE_S, SPEEDS, TIME, VALVE_CMD
from dbc.netns import netns_command, netns_unavailable_reason
from tcu.calibration import load_calibration
from tcu.node import SampleAge, TcuNode
from tcu.phases import ShiftPhase

from tests.lockstep_rig import INERTIA, Rig, WireFault, run_max_slip_error, walk

ROOT = Path(__file__).resolve().parents[1]
KINDS = {
    "PLANT_Speeds 1 ms late": (SPEEDS, 0.001, 0.001),
    "PLANT_Speeds 2 ms late": (SPEEDS, 0.002, 0.002),
    "PLANT_Speeds lost": (SPEEDS, 0.001, None),
    "TCU_ValveCmd 1 ms late": (VALVE_CMD, 0.001, 0.001),
    "TCU_ValveCmd 2 ms late": (VALVE_CMD, 0.002, 0.002),
    "TCU_ValveCmd lost": (VALVE_CMD, 0.001, None),
}
# the lockstep runs' max slip error, rad/s (ofb-int; the README's 2.86/4.93/2.94 are the offline runs')
LOCKSTEP = {"nominal": 2.855, "heavy": 4.927, "light": 2.947}
EXACT_RAD_S = 1e-9
INERTIA_TOLERANCE_RAD_S = 0.3
IDLE = int(ShiftPhase.IDLE)


SUITE_EVERY_MS, LONG_EVERY_MS = 15, 5  # the fault walk's spacing through the inertia phase


def walk_steps(n: int, i0: int, i1: int, every_ms: int) -> set[int]:
    return set(range(100, n, 100)) | set(range(i0, i1 + 1, every_ms))


@pytest.fixture(scope="module", params=[
    p for s in sorted(LOCKSTEP) for p in (pytest.param((s, SUITE_EVERY_MS), id=s),
                                          pytest.param((s, LONG_EVERY_MS), id=f"{s}-every-5ms", marks=pytest.mark.long))])
def walked(request):
    scenario, every_ms = request.param
    phase = Rig(scenario).run().rows("phase")
    inertia = np.flatnonzero(phase == INERTIA)
    i0, i1 = int(inertia[0]), int(inertia[-1]) + 1
    base, points = walk(scenario, KINDS, walk_steps(len(phase), i0, i1, every_ms))
    return scenario, base, points, (i0, i1), every_ms


def touched(p) -> range:
    """The steps a fault acts on: the TCU's steps of the frames it holds or drops and of the
    frame E2E drops after a lost one, the plant's steps that apply those commands."""
    return range(round(p.fault.at_s / SAMPLE_S), p.fault.last_step + 3)


def first_command_touched(p, i0: int) -> bool:
    return p.fault.message == VALVE_CMD and round(p.fault.at_s / SAMPLE_S) <= i0 <= p.fault.last_step


def test_walk(walked):
    scenario, base, points, (i0, i1), every_ms = walked
    e0 = run_max_slip_error(base)
    assert round(e0, 3) == LOCKSTEP[scenario]
    phase = base.rows("phase")
    assert len(points) == len(KINDS) * len(walk_steps(len(phase), i0, i1, every_ms))
    worst = {}
    for p in points:
        where = f"{scenario}: {p.kind} at {p.fault.at_s:.3f} s"
        assert p.late_samples == [] and p.late_commands == [], \
            f"{where}: off its timing at TCU steps {p.late_samples[:5]} (samples), {p.late_commands[:5]} (commands)"
        d = abs(p.max_error_rad_s - e0)
        steps = [k for k in touched(p) if k < len(phase)]
        if any(i0 <= k < i1 for k in steps):
            region, limit = "inertia", INERTIA_TOLERANCE_RAD_S
            if first_command_touched(p, i0):
                continue  # test_command_late_at_the_inertia_start
        elif all(phase[k] == IDLE for k in steps):
            region, limit = "away from the shift", EXACT_RAD_S
        else:
            region, limit = "fill, torque or lock-up", EXACT_RAD_S if p.fault.message == SPEEDS \
                else INERTIA_TOLERANCE_RAD_S
        worst[(p.kind, region)] = max(worst.get((p.kind, region), 0.0), d)
        assert d <= limit, f"{where} ({region}): max slip error {p.max_error_rad_s:.6f}, undisturbed {e0:.6f}"
    print(f"\n{scenario}: largest change of the max slip error (undisturbed {e0:.4f} rad/s)")
    for (kind, region), d in sorted(worst.items()):
        print(f"  {kind:24s} {region:24s} {d:.3g}")


def test_command_late_at_the_inertia_start(walked, request):
    """A command late or lost at the inertia phase's first sample. Open: the law's first
    command there is a one-sample dip to 0 A (the observer's open-loop estimate against the
    law's start, docs/timing.md), and the calibration was tuned with it; the plant that does
    not get it ends nominal 1.05 rad/s higher, light 0.39 (heavy 0.06)."""
    scenario, base, points, (i0, i1), _ = walked
    if scenario != "heavy":
        request.applymarker(pytest.mark.xfail(strict=True, reason="issue 24, open: the first inertia command"))
    e0 = run_max_slip_error(base)
    worst = max(abs(p.max_error_rad_s - e0) for p in points if first_command_touched(p, i0))
    assert worst <= INERTIA_TOLERANCE_RAD_S, f"{scenario}: {worst:.3f} rad/s"


def test_late_speeds_frame_is_the_newest_sample_and_makes_no_step():
    """The handshake by hand: step 2's PLANT_Speeds is held back and arrives with step 3's.
    The TCU takes step 2 on PLANT_Time of step 3, on step 1's speeds; the late frame makes no
    step, and step 3 runs on step 3's own speeds. (Before the fix the late frame made step 3,
    and step 3's speeds a step 4: one step behind for good.)"""
    node = TcuNode(load_calibration(), "ofb-int", mode="lockstep")
    plant = Codec(node.profile.database())

    def take(frame):
        for k in node.lockstep_steps(frame):
            node.compute(k, k * SAMPLE_S)

    held = None
    for k in range(6):
        take(plant.frame(TIME, {"SimTime": k * SAMPLE_S, "VehicleSpeed": 10.0}))
        speeds = plant.frame(SPEEDS, {"TurbineSpeed": 300.0, "ClutchBSlip": 100.0 - k, "EngineSpeed": 320.0})
        if k == 2:
            held = speeds
            continue
        if held is not None:
            take(held)
            held = None
        take(speeds)
    assert list(node.log.column("t_s") / SAMPLE_S) == pytest.approx([0, 1, 2, 3, 4, 5])
    assert list(node.log.column("in_slip_rad_s")) == pytest.approx([100, 99, 99, 97, 96, 95], abs=0.011)


@pytest.mark.skipif(netns_unavailable_reason() is not None,
                    reason=f"needs a private network namespace: {netns_unavailable_reason()}")
def test_rig_is_the_lockstep_run(tmp_path):
    """The rig and `tcu-hil run --mode lockstep` with the same faults (each kind and message
    around the heavy inertia phase, and PLANT_Speeds 1 ms late for 20 ms before the shift):
    the same inputs and commands, step for step, and the summary's max slip error."""
    faults = [WireFault(SPEEDS, 1.0, 0.020, 0.001), WireFault(SPEEDS, 3.9, 0.002, 0.002),
              WireFault(VALVE_CMD, 3.95, 0.001, None), WireFault(VALVE_CMD, 4.0, 0.002, 0.002),
              WireFault(SPEEDS, 4.05, 0.001, None)]
    rig = Rig("heavy")
    for f in faults:
        rig.add_fault(f)
    rig.run()
    out = tmp_path / "run"
    argv = [Path(sys.executable).with_name("tcu-hil"), "run", "--scenario", "heavy", "--mode", "lockstep",
            "--out", out, "--no-netns", "--no-plots", *[a for f in faults for a in ("--fault", f.spec())]]
    done = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "nodes" / "tcu.npz") as z:
        for c in ("sample_step", "valve_a_current_a", "valve_b_current_a", "phase", "in_slip_rad_s"):
            assert np.array_equal(z[c], rig.rows(c)), c
    assert abs(summary["max_abs_slip_error_rad_s"] - run_max_slip_error(rig)) <= EXACT_RAD_S
    injected = {i["fault"]: i["injected"] for side in ("by_plant", "by_tcu") for i in summary["injected"][side]["faults"]}
    assert injected == {f.spec(): round(f.window_s / SAMPLE_S) for f in faults}


def test_realtime_sample_age_from_the_plant_step():
    """Realtime: tick k's own sample is plant step k + c. A sample that comes late is 1 step
    old at the tick that repeats the old one and at the next, which gets only the late one;
    a late tick that already sees the next step does not make the later ticks' samples old."""
    age = SampleAge(window=8)
    steps = {k: k + 5 for k in range(40)}
    steps[20], steps[21] = 24, 25  # step 25 late: tick 20 repeats 24, tick 21 gets only 25
    steps[30] = 36  # tick 30 late: it sees step 36 already, its own at tick 31
    ages = [age(k, steps[k]) for k in range(40)]
    assert [k for k, a in enumerate(ages) if a] == [20, 21]
    assert ages[20] == ages[21] == 1
