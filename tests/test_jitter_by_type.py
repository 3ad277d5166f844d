"""Bus jitter against each shift type the driver's inputs give (issue 21): one control frame
held 1 or 2 ms (PLANT_Speeds, TCU_ValveCmd, DRIVER_Demand), walked through the inertia
phase of a power-off upshift, a coast downshift and a power-on (kickdown) downshift, in
lockstep: every 15 ms in the suite, every 5 ms with ``-m long`` (.ci/run runs it after the
README's test command; three times the CPU). The power-on upshift has its own walk, over the whole run, in
tests/test_late_frame.py.

Each manoeuvre is a scripted pedal and brake (tests/uds_rig.PedalScript), the TCU taking the
driver's demand from DRIVER_Demand. Each disturbed run is forked from the undisturbed one
just before its fault (tests/lockstep_rig.walk) and must show:
* from two periods after the fault on, every TCU step uses its own step's sample and the
  plant the command of the TCU's step before (the undisturbed timing);
* the max slip error of that shift within 0.3 rad/s of the undisturbed run's, except a
  command late at the inertia phase's first sample (issue 24's open item, as in
  tests/test_late_frame.py): reported, not asserted.
"""
from __future__ import annotations

import numpy as np
import pytest

from dbc.messages import DRIVER, SPEEDS, VALVE_CMD
from tcu.phases import ShiftType

from tests.lockstep_rig import INERTIA, Rig, run_max_slip_error, walk
from tests.uds_rig import PedalScript

KINDS = {
    "PLANT_Speeds 1 ms late": (SPEEDS, 0.001, 0.001),
    "PLANT_Speeds 2 ms late": (SPEEDS, 0.002, 0.002),
    "TCU_ValveCmd 1 ms late": (VALVE_CMD, 0.001, 0.001),
    "TCU_ValveCmd 2 ms late": (VALVE_CMD, 0.002, 0.002),
    "DRIVER_Demand 2 ms late": (DRIVER, 0.002, 0.002),
}
TOLERANCE_RAD_S = 0.3
# (knots: time s, pedal %, brake bar; the run's length s)
MANOEUVRES = {
    # 60 %, then off the pedal at 23 km/h (as tests/test_power_off_upshift.py)
    ShiftType.POWER_OFF_UP: (((0.0, 60.0), (1.2, 60.0), (1.4, 0.0)), 2.6),
    # 25 % to 2nd, then braked at 15 bar to a stop: the coast downshift at 8 km/h
    ShiftType.COAST_DOWN: (((0.0, 25.0, 0.0), (2.5, 25.0, 0.0), (2.7, 0.0, 0.0), (3.0, 0.0, 15.0)), 7.0),
    # 25 % to 2nd, 5 % to 29 km/h, then floored: the kickdown (as tests/test_downshift.py)
    ShiftType.POWER_ON_DOWN: (((0.0, 25.0), (2.2, 25.0), (2.4, 5.0), (4.0, 5.0), (4.25, 100.0)), 5.4),
}


def make(kind):
    knots, until_s = MANOEUVRES[kind]
    return lambda: Rig(plant=PedalScript(knots), driver=True, max_duration_s=until_s, after_shift_s=-1)


SUITE_EVERY_MS, LONG_EVERY_MS = 15, 5  # the walk's spacing


@pytest.fixture(scope="module", params=[
    p for k in sorted(MANOEUVRES) for p in (
        pytest.param((k, SUITE_EVERY_MS), id=ShiftType(k).name.lower()),
        pytest.param((k, LONG_EVERY_MS), id=f"{ShiftType(k).name.lower()}-every-5ms", marks=pytest.mark.long))])
def walked(request):
    kind, every_ms = request.param
    undisturbed = make(kind)().run()
    typ, phase = undisturbed.rows("shift_type"), undisturbed.rows("phase")
    first = int(np.argmax(typ == kind))
    assert typ[first] == kind, f"the manoeuvre gave no {ShiftType(kind).name}"
    inertia = np.flatnonzero((phase == INERTIA) & (np.arange(len(phase)) >= first))
    i0 = int(inertia[0])
    i1 = i0 + int(np.argmax(phase[i0:] != INERTIA))
    base, points = walk("", KINDS, range(i0, i1 + 1, every_ms), make=make(kind), from_row=first)
    return kind, base, points, first, (i0, i1), every_ms


def test_jitter_walk(walked):
    kind, base, points, first, (i0, i1), every_ms = walked
    e0 = run_max_slip_error(base, first)
    name = ShiftType(kind).name.lower()
    assert len(points) == len(KINDS) * len(range(i0, i1 + 1, every_ms))
    worst, first_cmd = {}, []
    for p in points:
        where = f"{name}: {p.kind} at {p.fault.at_s:.3f} s"
        assert p.late_samples == [] and p.late_commands == [], \
            f"{where}: off its timing at TCU steps {p.late_samples[:5]} (samples), {p.late_commands[:5]} (commands)"
        d = abs(p.max_error_rad_s - e0)
        if p.fault.message == VALVE_CMD and round(p.fault.at_s * 1e3) <= i0 <= p.fault.last_step:
            first_cmd.append((p.kind, round(d, 3)))
            continue
        worst[p.kind] = max(worst.get(p.kind, 0.0), d)
        assert d <= TOLERANCE_RAD_S, f"{where}: max slip error {p.max_error_rad_s:.4f}, undisturbed {e0:.4f}"
    print(f"\n{name}: inertia phase {i0}-{i1} ms, undisturbed max slip error {e0:.4f} rad/s; "
          f"largest change by kind: " + ", ".join(f"{k} {v:.3g}" for k, v in sorted(worst.items())) +
          f"; a command late at the inertia phase's first sample: {first_cmd}")
