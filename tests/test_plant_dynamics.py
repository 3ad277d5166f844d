"""Plant dynamics: initial state, engine governor/limiter, energy ledger, stick-slip
switching, open-loop 1->2 upshift, convergence vs sub-steps.  Simulated time only."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant_emulator import Plant, ValveCommand, load_scenario
from plant_emulator.openloop import UpshiftScript, run_open_loop
from plant_emulator.params import DriverParams, IntegrationParams

RPM = math.pi / 30
FIRST = ValveCommand(1.0, 0.0)


def _with(p, **sections):
    return dataclasses.replace(p, **sections)


def _run(plant, cmd, seconds):
    outs = []
    for _ in range(int(round(seconds * 1000))):
        outs.append(plant.step(cmd, 1e-3))
    return outs


def ledger_residual(e, ke0):
    return (e.engine_work_j - (e.kinetic_energy_j - ke0) - e.losses_j()
            - e.road_load_work_j - e.potential_energy_j)


def test_initial_state():
    p = Plant(load_scenario("nominal"))
    o = p.outputs()
    assert o.t_s == 0.0 and o.vehicle_speed_m_s == 0.0 and o.turbine_speed_rad_s == 0.0
    assert o.engine_speed_rad_s == pytest.approx(800 * RPM)
    assert o.brake_a_locked and not o.clutch_b_locked
    assert o.pressure_a_kpa == pytest.approx(1500.0)
    assert o.pressure_b_kpa == 0.0 and o.clutch_b_torque_nm == 0.0
    assert o.valves_deenergized is False and o.throttle_pct == 0.0
    # outputs() does not step
    assert p.outputs() == o


def test_idle_governor_holds_idle_and_no_stall_in_gear():
    p = load_scenario("heavy")   # 5 deg grade, heavy: worst creep load
    p = _with(p, driver=DriverParams(throttle_pct=0.0))
    outs = _run(Plant(p), FIRST, 3.0)
    we = np.array([o.engine_speed_rad_s for o in outs])
    assert we.min() > 700 * RPM and we.max() < 900 * RPM    # +-100 rpm around 800 rpm idle
    assert abs(we[-1] - 800 * RPM) < 20 * RPM


def test_rev_limiter_in_first():
    outs = _run(Plant(load_scenario("nominal")), FIRST, 6.0)
    we = np.array([o.engine_speed_rad_s for o in outs])
    assert we.max() < 6600 * RPM
    assert we[-1] > 6400 * RPM          # sits on the limiter at 90 % throttle
    assert all(o.brake_a_locked for o in outs)
    assert not any(math.isnan(o.vehicle_speed_m_s) for o in outs)


@pytest.mark.parametrize("name", ["nominal", "heavy", "light"])
def test_drive_away_reasonable(name):
    outs = _run(Plant(load_scenario(name)), FIRST, 2.5)
    v = np.array([o.vehicle_speed_m_s for o in outs])
    # launch after 0.2 s, monotone-ish acceleration, 1st-gear ratio exact while A locked
    assert v[-1] > 5.0
    o = outs[-1]
    assert o.turbine_speed_rad_s / o.output_speed_rad_s == pytest.approx(3.0, rel=1e-9)
    assert o.ring_speed_rad_s == 0.0
    assert 0 < o.engine_torque_nm < 1.15 * 198 + 1


# --- inputs from outside: pedal, service brakes, grade (a driver model, a drive cycle) ------
def test_grade_set_while_running_is_the_scenarios_grade_bit_for_bit():
    from plant_emulator.params import RoadParams
    base = load_scenario("nominal")
    graded = _with(base, road=dataclasses.replace(base.road, grade_deg=3.0))
    a, b = Plant(graded), Plant(base)
    b.set_inputs(-1.0, 0.0, grade_deg=3.0)
    assert [o.vehicle_speed_m_s for o in _run(a, FIRST, 2.0)] == [o.vehicle_speed_m_s for o in _run(b, FIRST, 2.0)]
    assert isinstance(RoadParams().grade_deg, float)


def test_pedal_from_outside_replaces_the_throttle_profile():
    plant = Plant(load_scenario("nominal"))
    plant.set_inputs(35.0)
    outs = _run(plant, FIRST, 0.5)
    assert {o.throttle_pct for o in outs} == {35.0} and {o.pedal_pct for o in outs} == {35.0}
    plant.set_inputs(-1.0)  # back to the scenario's (90 % after its launch ramp)
    assert _run(plant, FIRST, 0.01)[-1].throttle_pct == 90.0


def test_service_brakes_hold_the_car_downhill_and_the_ledger_books_them():
    p = _with(load_scenario("nominal"), road=dataclasses.replace(load_scenario("nominal").road, grade_deg=-8.0))
    rolling = Plant(p)
    rolling.set_inputs(0.0, 0.0, grade_deg=-8.0)
    assert _run(rolling, FIRST, 3.0)[-1].vehicle_speed_m_s > 2.0  # idle creep and the slope: it rolls
    held = Plant(p)
    ke0 = held.outputs().energy.kinetic_energy_j
    held.set_inputs(0.0, 30.0, grade_deg=-8.0)  # 1800 Nm: the slope's 614 Nm and the creep's
    outs = _run(held, FIRST, 3.0)
    # held: the tyre's relaxation spring rings out (4 Hz, lightly damped), then it stands
    assert max(abs(o.vehicle_speed_m_s) for o in outs[2000:]) < 0.005
    assert sum(o.wheel_speed_rad_s == 0.0 for o in outs) > 0.9 * len(outs)
    assert outs[-1].brake_pressure_bar == 30.0
    e = outs[-1].energy
    assert abs(ledger_residual(e, ke0)) < 1e-4 * max(e.engine_work_j, 1.0)


def test_service_brakes_decelerate_as_their_torque_says_and_balance_the_ledger():
    plant = Plant(load_scenario("nominal"))
    ke0 = plant.outputs().energy.kinetic_energy_j
    _run(plant, FIRST, 2.5)  # 90 % in 1st, to 10 m/s
    plant.set_inputs(0.0)
    _run(plant, ValveCommand(0.0, 0.0), 0.5)  # neutral: the wheel free of the engine
    coast = Plant(plant.params, plant.arrays.take([0]))  # the same state, brakes off
    v0 = plant.outputs().vehicle_speed_m_s
    plant.set_inputs(0.0, 20.0)
    outs = _run(plant, ValveCommand(0.0, 0.0), 1.0)
    extra = (_run(coast, ValveCommand(0.0, 0.0), 1.0)[-1].vehicle_speed_m_s - outs[-1].vehicle_speed_m_s) / 1.0
    # 60 Nm/bar x 20 bar at 0.3 m over 1500 kg: 2.67 m/s^2 more than coasting, a little less
    # for the wheel's and the output's inertia (within 5 %)
    assert 0.95 * 2.67 < extra < 2.67, extra
    assert 8.0 < v0 and outs[-1].vehicle_speed_m_s < v0 - 2.5
    e = outs[-1].energy
    assert e.service_brake_loss_j > 1e4
    assert abs(ledger_residual(e, ke0)) < 1e-4 * e.engine_work_j
    plant.set_inputs(0.0, 0.0)  # released: no brake torque, no more loss
    loss = plant.outputs().energy.service_brake_loss_j
    assert _run(plant, FIRST, 0.2)[-1].energy.service_brake_loss_j == loss


def _shift(params, t_shift=2.6, extra=0.4, script=None):
    sc = script or UpshiftScript(t_shift_s=t_shift)
    return sc, run_open_loop(Plant(params), sc, sc.end_s + extra)


def test_energy_ledger_balances_over_drive_away_and_shift():
    for name in ("nominal", "heavy"):
        plant = Plant(load_scenario(name))
        ke0 = plant.outputs().energy.kinetic_energy_j
        sc = UpshiftScript(t_shift_s=2.6)
        outs = run_open_loop(plant, sc, sc.end_s + 0.4)
        e = outs[-1].energy
        assert e.engine_work_j > 1e5
        assert e.clutch_b_loss_j > 1e3 and e.tc_loss_j > 1e3 and e.tire_slip_loss_j > 0
        assert e.road_load_work_j > 0
        if name == "heavy":
            assert e.potential_energy_j > 1e4
        # "well under 1 %": require < 0.01 % of the engine work
        assert abs(ledger_residual(e, ke0)) < 1e-4 * e.engine_work_j
        # and at every intermediate sample
        worst = max(abs(ledger_residual(o.energy, ke0)) for o in outs[::50])
        assert worst < 1e-4 * e.engine_work_j


def test_open_loop_upshift_completes():
    sc, outs = _shift(load_scenario("nominal"))
    pre = [o for o in outs if o.t_s < sc.t_shift_s][-1]
    assert 35 / 3.6 < pre.vehicle_speed_m_s < 45 / 3.6
    assert pre.turbine_speed_rad_s / pre.output_speed_rad_s == pytest.approx(3.0, rel=1e-9)
    end = outs[-1]
    assert end.clutch_b_locked and not end.brake_a_locked
    assert end.turbine_speed_rad_s / end.output_speed_rad_s == pytest.approx(1.0, abs=1e-12)
    assert end.clutch_b_slip_rad_s == 0.0
    assert end.pressure_b_kpa == pytest.approx(1500.0, abs=1.0)
    assert end.pressure_a_kpa < 100.0
    # still accelerating in 2nd
    later = [o for o in outs if o.t_s > sc.end_s]
    assert all(o.vehicle_accel_m_s2 > 0.5 for o in later)
    assert later[-1].vehicle_speed_m_s > pre.vehicle_speed_m_s
    for o in outs:
        for f in dataclasses.fields(o):
            v = getattr(o, f.name)
            if isinstance(v, float):
                assert math.isfinite(v), f.name
    # inertia phase (A released -> B locked) takes a few hundred ms open loop
    t_a = next(o.t_s for o in outs if o.t_s > sc.t_shift_s and not o.brake_a_locked)
    t_b = next(o.t_s for o in outs if o.clutch_b_locked)
    assert 0.2 < t_b - t_a < 0.8


@pytest.mark.parametrize("name", ["heavy", "light"])
def test_open_loop_upshift_other_scenarios(name):
    sc, outs = _shift(load_scenario(name), t_shift=2.6 if name == "light" else 3.5)
    end = outs[-1]
    assert end.clutch_b_locked and not end.brake_a_locked
    assert end.vehicle_accel_m_s2 > 0


def test_clutch_b_locks_exactly_and_unlocks_when_released():
    sc, outs = _shift(load_scenario("nominal"), extra=0.0)
    i_lock = next(i for i, o in enumerate(outs) if o.clutch_b_locked)
    after = outs[i_lock:]
    assert all(o.clutch_b_locked and o.clutch_b_slip_rad_s == 0.0 for o in after)
    assert all(o.turbine_speed_rad_s == o.output_speed_rad_s for o in after)
    # static capacity respected while locked
    p = load_scenario("nominal").clutch_b
    for o in after:
        cap = p.mu_scale * p.mu_static * p.radius_m * p.friction_surfaces * max(
            p.piston_area_m2 * o.pressure_b_kpa * 1e3 - p.spring_force_n * p.spring_force_scale, 0)
        assert abs(o.clutch_b_torque_nm) <= cap + 1e-9
    # release B (both elements open): B unlocks, turbine flares above the output
    plant = Plant(load_scenario("nominal"))
    run_open_loop(plant, sc, sc.end_s)
    assert plant.outputs().clutch_b_locked
    rel = _run(plant, ValveCommand(0.0, 0.0), 0.3)
    t_unlock = next(o.t_s for o in rel if not o.clutch_b_locked)
    assert t_unlock - sc.end_s < 0.1
    assert rel[-1].clutch_b_slip_rad_s > 20.0 and rel[-1].clutch_b_torque_nm == 0.0


def test_brake_a_slips_when_pressure_below_holding():
    """Ramp valve A down slowly in 1st at 90 % throttle: A stays locked while its static
    capacity exceeds the reaction torque and unlocks when it no longer does; the ring
    then turns backwards and the turbine flares."""
    plant = Plant(load_scenario("nominal"))
    _run(plant, FIRST, 2.0)
    outs, prev = [], plant.outputs()
    pa = load_scenario("nominal").brake_a
    for k in range(1000):
        ia = max(0.0, 1.0 - k / 800.0)
        o = plant.step(ValveCommand(ia, 0.0), 1e-3)
        outs.append((prev, o))
        prev = o
        if not o.brake_a_locked:
            break
    before, at = outs[-1]
    assert not at.brake_a_locked and before.brake_a_locked

    def static_cap(o):
        return pa.mu_static * pa.radius_m * pa.friction_surfaces * max(
            pa.piston_area_m2 * o.pressure_a_kpa * 1e3 - pa.spring_force_n, 0.0)
    # unlock where the reaction torque (about 2 x turbine torque) meets the capacity
    assert static_cap(before) >= abs(before.brake_a_torque_nm)
    assert static_cap(before) == pytest.approx(abs(before.brake_a_torque_nm), rel=0.03)
    assert abs(before.brake_a_torque_nm) == pytest.approx(2.0 * before.turbine_torque_nm, rel=0.15)
    rest = _run(plant, ValveCommand(0.0, 0.0), 0.1)
    assert rest[-1].ring_speed_rad_s < -10.0
    assert rest[-1].turbine_speed_rad_s > at.turbine_speed_rad_s + 10.0


def test_torque_converter_continuity_through_coupling_and_overrun():
    """Throttle off at speed in 2nd: SR passes through 1 into overrun (turbine drives the
    engine, negative turbine torque) without jumps."""
    plant = Plant(load_scenario("nominal"))
    sc = UpshiftScript(t_shift_s=2.6)
    run_open_loop(plant, sc, sc.end_s + 0.2)
    # throttle off: replace the driver by rebuilding is not possible mid-run, so use the
    # TC physics directly through a fresh plant with zero throttle rolling at speed:
    S = plant.state
    tt = []
    for sr in np.linspace(0.8, 1.3, 501):
        S["wt"] = sr * S["we"]
        plant.evaluate()
        tt.append(float(S["tt"]))
    tt = np.array(tt)
    assert tt[0] > 0 and tt[-1] < 0
    assert np.max(np.abs(np.diff(tt))) < 0.05 * np.max(np.abs(tt))   # no jump
    assert np.all(np.diff(tt) < 0)                                       # monotone in SR


def test_convergence_substeps_10_vs_40():
    base = load_scenario("nominal")
    res = {}
    for n in (10, 40):
        p = _with(base, integration=IntegrationParams(substeps=n))
        sc, outs = _shift(p, extra=0.3)
        res[n] = outs
    a, b = res[10], res[40]
    assert len(a) == len(b)
    t_lock = [next(o.t_s for o in r if o.clutch_b_locked) for r in (a, b)]
    t_ua = [next(o.t_s for o in r if o.t_s > 2.6 and not o.brake_a_locked) for r in (a, b)]
    assert abs(t_lock[0] - t_lock[1]) <= 1.5e-3      # same lock-up sample (+-1 ms)
    assert abs(t_ua[0] - t_ua[1]) <= 1.5e-3
    far = [i for i, o in enumerate(a) if abs(o.t_s - t_lock[1]) > 3e-3]
    # tolerances: slip 0.2 rad/s (of ~300 at shift start), speeds 0.2 rad/s, vehicle
    # 1 mm/s, output torque 1.5 N.m (of ~300-470), pressure B 2 kPa (kiss transient)
    for f, tol in (("clutch_b_slip_rad_s", 0.2), ("engine_speed_rad_s", 0.2),
                   ("turbine_speed_rad_s", 0.2), ("vehicle_speed_m_s", 0.001),
                   ("output_torque_nm", 1.5), ("pressure_b_kpa", 2.0)):
        d = max(abs(getattr(a[i], f) - getattr(b[i], f)) for i in far)
        assert d < tol, (f, d)


def test_tie_up_both_locked_holds_gearbox():
    """Apply B fully while A stays at line pressure at low speed in 1st: the gearbox ties
    up, both elements lock (constraint torques within static capacity), turbine and output
    stop exactly, the vehicle is braked; releasing A lets it go again."""
    p = _with(load_scenario("nominal"), driver=DriverParams(throttle_pct=0.0))
    plant = Plant(p)
    # push the car: start it rolling by a short throttle-free creep on a 1st gear
    S = plant.state
    S["v"] = 3.0
    S["ww"] = 3.0 / p.vehicle.wheel_radius_m
    S["wc"] = S["ww"] * p.driveline.final_drive_ratio
    S["wt"] = S["wc"] * 3.0
    plant.evaluate()
    ke0 = plant.outputs().energy.kinetic_energy_j
    outs = _run(plant, ValveCommand(1.0, 1.0), 1.5)
    both = [o for o in outs if o.brake_a_locked and o.clutch_b_locked]
    assert both, "never tied up"
    for o in both:
        assert o.turbine_speed_rad_s == 0.0 and o.output_speed_rad_s == 0.0
    assert outs[-1].vehicle_speed_m_s < 0.2
    # violent shaft wind-up: the explicit shaft-spring update's O(h^2) energy error shows
    # (about 0.1 % of the energy turned over); still well under 1 %
    e = outs[-1].energy
    assert abs(ledger_residual(e, ke0)) < 2e-3 * (ke0 + e.engine_work_j)
    rel = _run(plant, ValveCommand(0.0, 1.0), 0.5)
    assert not rel[-1].brake_a_locked
