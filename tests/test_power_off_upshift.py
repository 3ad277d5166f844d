"""The power-off (lift-foot) 1->2 upshift in the in-memory lockstep rig (tests/uds_rig.py, no
bus, no clock): the driver floors 60 % in 1st and lifts off at 23 km/h, the pedal falling at
300 %/s (the driver model's rate limit). The schedule holds the upshift until the pedal rests
(held_lift_foot), the shift is typed power-off, its fill keeps B just above its kiss point, it
has no torque phase, and its inertia phase tracks the longer reference (docs/controller.md,
"The power-off upshift"). Tolerances are stated at each assert, with the measured value. A
sweep case with a weak valve shows the fill waiting for B to bite."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from plant_emulator.core import Y
from tcu import core
from tcu.phases import ShiftPhase, ShiftReason, ShiftType
from tcu.shift_schedule import load_shift_schedule

from .uds_rig import PedalScript, Rig

SPEEDS_ID = 0xA0
LIFT_S, PEDAL_PCT, RATE_PCT_PER_S = 1.2, 60.0, 300.0
SCHED = load_shift_schedule()


# 60 %, released at 300 %/s from LIFT_S (the driver model's rate limit)
LIFT = ((0.0, PEDAL_PCT), (LIFT_S, PEDAL_PCT), (LIFT_S + PEDAL_PCT / RATE_PCT_PER_S, 0.0))


def drive(until_s=3.0, drop=None, schedule=None):
    plant = PedalScript(LIFT)
    rig = Rig(plant=plant, driver=True, diagnostics=False, after_shift_s=-1, max_duration_s=until_s)
    if schedule is not None:
        rig.node.set_calibration(rig.node.cal, schedule=schedule)
    rig.drop = drop
    rows = []
    while rig.step():
        o, y = rig.node.logic.out[0], plant.y
        rows.append((rig.k * 1e-3, o[core.O.current_gear], o[core.O.shift_phase], o[core.O.shift_type],
                     o[core.O.slip_error_rad_s], y[Y.vehicle_accel_m_s2], o[core.O.shift_reason],
                     y[Y.pedal_pct], y[Y.clutch_b_locked], y[Y.brake_a_locked]))
    return np.array(rows)


def the_upshift(r):
    """(first row out of idle, first row idle again) of the one upshift."""
    busy = np.flatnonzero(r[:, 2] != ShiftPhase.IDLE)
    j = busy[0]
    k = j + int(np.argmax(r[j:, 2] == ShiftPhase.IDLE))
    return j, k


@pytest.fixture(scope="module")
def lift():
    return drive()


def test_the_lift_foot_upshift_waits_for_the_pedal_and_is_typed_power_off(lift):
    r = lift
    j, k = the_upshift(r)
    held = np.flatnonzero(r[:, 6] == ShiftReason.HELD_LIFT_FOOT)
    assert len(held) and held[-1] < j  # held while the pedal fell (measured 1.29 .. 1.46 s)
    assert r[j, 7] < SCHED.power_on_pedal_min_pct  # started at rest (0 %), not on the way down
    assert set(r[j:k, 3]) == {ShiftType.POWER_OFF_UP}
    assert r[k, 1] == 2 and r[k + 50, 8] == 1.0 and r[k + 50, 9] == 0.0  # 2nd: B locked, A open
    phases = set(r[j:k, 2].astype(int))
    assert ShiftPhase.TORQUE not in phases and {ShiftPhase.FILL, ShiftPhase.INERTIA} <= phases


def test_the_inertia_phase_tracks_the_longer_reference(lift):
    r = lift
    j, k = the_upshift(r)
    inertia = r[j:k][r[j:k, 2] == ShiftPhase.INERTIA]
    # lock-up before the reference's end (0.6 s), not by its time limit: measured 0.550 s
    assert SCHED.power_off_ref_duration_s - 0.1 < len(inertia) * 1e-3 < SCHED.power_off_ref_duration_s
    # measured 4.96 rad/s (6.8 with a fixed fill; the first 50 ms: brake A letting go); within
    # the 10
    assert np.abs(inertia[:, 4]).max() < 8.0


def test_the_coasting_car_is_not_pushed_as_the_power_on_sequence_would(lift):
    """The surge: the car's largest acceleration from the shift's start to 0.3 s after it,
    while the driver has lifted off. The power-off sequence: measured 0.41 m/s². The same
    lift with the power-on sequence (power_on_pedal_min_pct 0 types it power-on): 1.63 m/s²,
    its fill margin and torque phase pulling the turbine down before its inertia phase."""
    def surge(r):
        j, k = the_upshift(r)
        return float(r[j:k + 300, 5].max())
    assert surge(lift) < 0.6
    power_on = drive(schedule=dataclasses.replace(SCHED, power_on_pedal_min_pct=0.0))
    j, _ = the_upshift(power_on)
    assert power_on[j, 3] == ShiftType.POWER_ON_UP
    assert surge(power_on) > 1.2


@pytest.mark.parametrize("phase, lands_in", [(ShiftPhase.FILL, 1), (ShiftPhase.INERTIA, 2),
                                             (ShiftPhase.LOCKUP, 2)])
def test_a_speed_timeout_in_each_phase_of_the_power_off_upshift(lift, phase, lands_in):
    """PLANT_Speeds lost for 12 ms (a timeout) 2 ms into the phase: in the fill the shift
    returns to 1st, from the inertia phase on it finishes into 2nd open loop; either way the
    gear the TCU reports is the plant's."""
    j, k = the_upshift(lift)
    k0 = j + int(np.argmax(lift[j:k, 2] == phase)) + 2
    r = drive(drop=lambda f, kk: f.arbitration_id == SPEEDS_ID and k0 <= kk < k0 + 12)
    aborted = np.flatnonzero(np.isin(r[k0:k0 + 30, 2], (ShiftPhase.ABORT_RETURN, ShiftPhase.ABORT_RAMP))) + k0
    assert len(aborted), set(r[k0:k0 + 30, 2].astype(int))
    kind = ShiftPhase.ABORT_RETURN if lands_in == 1 else ShiftPhase.ABORT_RAMP
    assert set(r[aborted, 2]) == {kind}
    last = aborted[0]
    while r[last + 1, 2] == kind:
        last += 1
    if lands_in == 1:  # back in 1st: brake A holds, clutch B open
        assert r[last, 1] == 1 and (r[last, 9], r[last, 8]) == (1.0, 0.0)
    else:  # on into 2nd: idle in 2nd when the ramp ends, the plant's clutch B locked
        assert r[last + 1, 2] in (ShiftPhase.IDLE, ShiftPhase.FAULT) and r[last + 1, 1] == 2
        assert (r[last + 50, 8], r[last + 50, 9]) == (1.0, 0.0)
    assert r[-1, 1] == 2  # 2nd in the end, whichever way (the schedule asks again)


def test_the_fill_waits_for_a_weak_valves_b_to_bite():
    """Sweep case 169 of seed 1 (tests/data/sweep_power_off_weak_valve_seed1.toml): valve B at
    0.85 of its gain, a 1.09 spring. B's hold at the fill time is short of its true kiss point.
    The fill holds on, its hold rising, until B bites or power_off_fill_max_s (measured: B bit
    at 0.617 s of the 0.65 s limit, 7.13 rad/s, a pass; with the earlier 0.4 s limit and 400
    kPa/s, 6.67, and with 0.55 s and 400 kPa/s, 10.97: B bit all at once on a hold that had
    risen too far). The same case with the fill ended at its fill time (the fixed fill):
    38.27 rad/s, B still stroking when the law asked for torque."""
    from hil_scripts.envelope.shift_types import SHIFTS, options_for
    from hil_scripts.envelope.sweep import SWEEP_OPTIONS
    from hil_scripts.envelope.verdict import verdict
    from hil_scripts.results.metrics import summarize
    from hil_scripts.sim.closed_loop import simulate
    from plant_emulator import load_scenario
    from tcu.calibration import load_calibration
    case = load_scenario(Path(__file__).parent / "data" / "sweep_power_off_weak_valve_seed1.toml")
    sweep = SHIFTS["power_off_up"]

    def run(schedule):
        rec = simulate(case, load_calibration(), "ofb-int", dataclasses.replace(options_for(sweep, SWEEP_OPTIONS),
                                                                                  schedule=schedule))
        return summarize(rec), float((rec["phase"] == ShiftPhase.FILL).sum()) * 1e-3

    waits, fill_s = run(None)
    assert verdict(waits, sweep.criteria) == [], waits
    assert fill_s > load_calibration().shift.fill_s + 0.1  # it waited (measured 0.617 s against 0.15)
    fixed, fixed_fill_s = run(dataclasses.replace(SCHED, power_off_fill_max_s=0.0))
    assert fixed_fill_s == pytest.approx(load_calibration().shift.fill_s, abs=2e-3)
    assert fixed["max_abs_slip_error_rad_s"] > 20.0, fixed  # measured 38.27
