"""The 2->1 downshift (tcu/downshift.py) in the in-memory lockstep rig: the plant drives a
speed trace with its driver model and the TCU shifts on its schedule (tests/uds_rig.py, no
bus, no clock). A braked stop gives the coast downshift near standstill, a floored pedal at
25 km/h the power-on one; a speed timeout in each of their phases ends in a gear the plant
agrees with. Tolerances are stated at each assert."""
from __future__ import annotations

import numpy as np
import pytest

from plant_emulator.core import Y
from plant_emulator.cycle import DriveCycle
from plant_emulator.driver_model import CyclePlant
from plant_emulator.scenario import load_scenario
from tcu import core
from tcu.phases import ShiftPhase, ShiftReason, ShiftType

from .uds_rig import PedalScript, Rig

SPEEDS_ID = 0xA0
# launch, 2nd at 30 km/h, then a braked stop (1.1 m/s^2): the coast downshift at the down line (8 km/h)
STOP = DriveCycle("stop", (0.0, 1.0, 6.0, 7.0, 14.5, 16.0), (0.0, 0.0, 30.0, 30.0, 0.0, 0.0))
# launch, 2nd at 25 km/h, then 25 -> 55 km/h in 3 s: more than 2nd gives, the pedal floored
FLOOR = DriveCycle("floor", (0.0, 2.0, 10.0, 16.0, 19.0, 22.0), (0.0, 0.0, 25.0, 25.0, 55.0, 55.0))


def drive(cycle, until_s, drop=None):
    plant = CyclePlant(load_scenario("nominal"), cycle)
    rig = Rig(plant=plant, driver=True, diagnostics=False, after_shift_s=-1, max_duration_s=until_s)
    rig.drop = drop
    rows = []
    while rig.step():
        o, y = rig.node.logic.out[0], plant.y
        rows.append((rig.k * 1e-3, o[core.O.current_gear], o[core.O.shift_phase], o[core.O.shift_type],
                     o[core.O.slip_error_rad_s], y[Y.vehicle_accel_m_s2], y[Y.brake_a_torque_nm],
                     y[Y.clutch_b_locked], y[Y.brake_a_locked], y[Y.vehicle_speed_m_s] * 3.6))
    return rig, np.array(rows)


def downshifts(r):
    """(start row, end row, type) of each 2->1: out of idle in 2nd, idle again in 1st."""
    t, gear, phase, typ = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
    out, j = [], 1
    while j < len(r):
        if phase[j] != ShiftPhase.IDLE and phase[j - 1] == ShiftPhase.IDLE and gear[j - 1] == 2:
            k = j
            while k < len(r) and phase[k] != ShiftPhase.IDLE:
                k += 1
            out.append((j, k, int(typ[j])))
            j = k
        j += 1
    return out


@pytest.fixture(scope="module")
def stop():
    return drive(STOP, 16.0)


def test_a_braked_stop_downshifts_to_1st_near_standstill(stop):
    rig, r = stop
    (j, k, typ), = downshifts(r)
    assert typ == ShiftType.COAST_DOWN and r[k, 1] == 1 and r[k - 1, 2] == ShiftPhase.LOCKUP
    # at the down line for a closed pedal (8 km/h) raised by the deceleration: 0.35 s x 1.1 m/s^2
    # (3.96 km/h/s) = 1.39 km/h, so 9.4 km/h, within a step of braking (measured 9.45; 7.9 before)
    assert 9.0 <= r[j, 9] <= 9.9
    assert (r[k:, 1] == 1).all() and r[-1, 8] == 1.0  # 1st from there on, and the plant's brake A locked
    assert r[k, 0] - r[j, 0] < 1.0  # the whole shift within 1 s
    inertia = r[j:k][r[j:k, 2] == ShiftPhase.INERTIA]
    assert np.abs(inertia[:, 4]).max() <= 4.0  # the bound is 10 (measured 1.43; 2.25 with the 20 ms sync filter; 6.3 before the low-pass)
    # no tie-up: brake A carries no torque while clutch B still holds 2nd
    tie = r[j:k][(r[j:k, 7] == 1.0)]
    assert np.abs(tie[:, 6]).max() < 5.0
    # the car's deceleration stays that of the braking (1.1 m/s^2), within 0.8 m/s^2 over the shift
    assert np.abs(r[j:k + 200, 5] + 1.1).max() < 0.8


def test_the_floored_pedal_in_2nd_gives_a_power_on_downshift_and_back_up():
    rig, r = drive(FLOOR, 22.0)
    (j, k, typ), = downshifts(r)
    assert typ == ShiftType.POWER_ON_DOWN and r[k, 1] == 1
    assert 15.9 <= r[j, 0] <= 16.6  # as the trace steepens
    assert r[k, 0] - r[j, 0] < 1.0
    inertia = r[j:k][r[j:k, 2] == ShiftPhase.INERTIA]
    # the 10 rad/s: measured 8.02 (8.7 with the 20 ms sync filter; 15.0 before the release
    # waited for B's pressure and the reference's 1st-gear slip was low-passed, docs/controller.md)
    assert np.abs(inertia[:, 4]).max() < 10.0
    assert r[-1, 1] == 2  # and up again under power once 1st has pulled to the up line


@pytest.mark.parametrize("phase, lands_in", [(ShiftPhase.FILL, 2), (ShiftPhase.TORQUE, 2),
                                             (ShiftPhase.INERTIA, 1), (ShiftPhase.LOCKUP, 1)])
def test_a_speed_timeout_in_each_phase_of_the_coast_downshift(stop, phase, lands_in):
    """PLANT_Speeds lost for 12 ms (a timeout: 3 periods + 1/2) 2 ms into the phase: before the
    inertia phase the shift returns to 2nd (and runs again once the speeds are back, as the
    schedule still asks for it), from it on it finishes into 1st open loop; either way the
    gear the TCU reports is the plant's."""
    _, r0 = stop
    (j, k, _), = downshifts(r0)
    k0 = j + int(np.argmax(r0[j:k, 2] == phase)) + 2  # the step, 2 ms into the phase
    rig, r = drive(STOP, 16.0, drop=lambda f, k: f.arbitration_id == SPEEDS_ID and k0 <= k < k0 + 12)
    aborted = np.flatnonzero(np.isin(r[k0:k0 + 30, 2], (ShiftPhase.ABORT_RETURN, ShiftPhase.ABORT_RAMP))) + k0
    assert len(aborted), set(r[k0:k0 + 30, 2].astype(int))
    kind = ShiftPhase.ABORT_RETURN if lands_in == 2 else ShiftPhase.ABORT_RAMP
    assert set(r[aborted, 2]) == {kind}
    last = aborted[0]
    while r[last + 1, 2] == kind:  # to the end of the abort (the open-loop ramp takes 0.3 s)
        last += 1
    if lands_in == 2:  # back in 2nd: the plant's clutch B holds, brake A is open
        assert r[last, 1] == 2 and (r[last, 8], r[last, 7]) == (0.0, 1.0)
    else:  # on into 1st: idle in 1st when the ramp ends, the plant's brake A locked
        assert r[last + 1, 2] in (ShiftPhase.IDLE, ShiftPhase.FAULT) and r[last + 1, 1] == 1
        assert (r[last + 50, 8], r[last + 50, 7]) == (1.0, 0.0)
    assert (r[-1000:, 1] == 1).all() and r[-1, 8] == 1.0  # and 1st at the stop, whichever way


# --- the driver's change of mind -------------------------------------------------------------
# 25 % to 2nd, 5 % to 29 km/h, then the pedal floored (a kickdown at 4.22 s); the knots after
# it lift off again at 300 %/s in its inertia phase (4.6 s) or in its fill (4.3 s)
KICK = ((0.0, 25.0), (2.2, 25.0), (2.4, 5.0), (4.0, 5.0), (4.25, 100.0))
LIFT_IN_INERTIA = KICK + ((4.6, 100.0), (4.933, 0.0))
LIFT_IN_FILL = KICK + ((4.3, 100.0), (4.633, 0.0))


def manoeuvre(knots, until_s=6.5):
    plant = PedalScript(knots)
    rig = Rig(plant=plant, driver=True, diagnostics=False, after_shift_s=-1, max_duration_s=until_s)
    rows = []
    while rig.step():
        o, y = rig.node.logic.out[0], plant.y
        rows.append((rig.k * 1e-3, o[core.O.current_gear], o[core.O.shift_phase], o[core.O.shift_type],
                     o[core.O.slip_error_rad_s], o[core.O.requested_gear], o[core.O.shift_reason],
                     y[Y.clutch_b_locked], y[Y.brake_a_locked]))
    return np.array(rows)


def test_the_kickdown_without_a_lift_reaches_1st():
    r = manoeuvre(KICK, 5.5)
    (j, k, typ), = downshifts(r[:, (0, 1, 2, 3)])
    assert typ == ShiftType.POWER_ON_DOWN and r[j, 6] == ShiftReason.KICKDOWN and r[k, 1] == 1


def test_a_lift_in_the_kickdowns_inertia_phase_calls_it_off_back_to_2nd():
    """The pedal released: at 61 % and 32 km/h 2nd is above the up line, the kickdown is no
    longer latched, and the schedule asks for 2nd again (reason up_line). B's law takes the
    slip back to zero on a no-lurch reference, B locks, and 2nd stays: no abort, no 1st."""
    r = manoeuvre(LIFT_IN_INERTIA)
    (j, k, typ), = downshifts(r[:, (0, 1, 2, 3)])
    assert typ == ShiftType.POWER_ON_DOWN
    called = j + int(np.argmax(r[j:k, 5] == 2))
    assert r[called, 2] == ShiftPhase.INERTIA and r[called, 6] == ShiftReason.UP_LINE
    assert set(r[j:k, 2].astype(int)) <= {ShiftPhase.FILL, ShiftPhase.TORQUE, ShiftPhase.INERTIA, ShiftPhase.LOCKUP}
    assert (r[k:, 1] == 2).all() and (r[k + 50, 7], r[k + 50, 8]) == (1.0, 0.0)  # 2nd: B locked, A open
    assert r[k, 0] - r[called, 0] < 0.6  # back within the reference's 0.3 s + lock-up (measured 0.5 s)
    # the way back: measured 2.9 rad/s (without the call-off the slip error ran to 60-85 rad/s
    # as the freed turbine was no longer driven up, docs/controller.md); before it, the
    # kickdown's own (the bound of the test above)
    assert np.abs(r[called:k, 4]).max() < 6.0 and np.abs(r[j:called, 4]).max() < 10.0


def test_a_lift_in_the_kickdowns_fill_returns_at_once():
    r = manoeuvre(LIFT_IN_FILL, 5.5)
    (j, k, _), = downshifts(r[:, (0, 1, 2, 3)])
    assert set(r[j:k, 2].astype(int)) <= {ShiftPhase.FILL, ShiftPhase.TORQUE}
    assert r[k, 0] - r[j, 0] < 0.3 and (r[k:, 1] == 2).all()
    assert (r[j:, 7] == 1.0).all()  # B never let go of 2nd
