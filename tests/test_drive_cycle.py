"""Drive cycles (plant_emulator.cycle), the driver model that follows them and the plant it
drives (plant_emulator.driver_model). Simulated time only; tolerances stated at each assert."""
from __future__ import annotations

import math

import numpy as np
import pytest

from plant_emulator import ValveCommand, load_scenario
from plant_emulator.core import Y
from plant_emulator.cycle import CycleError, DriveCycle, load_cycle, parse_cycle, shipped_cycles
from plant_emulator.driver_model import DRIVER_PERIOD_S, CyclePlant, DriverModel
from plant_emulator.params import DriverModelParams

FIRST = ValveCommand(1.0, 0.0)


# --- the files -----------------------------------------------------------------------------
def test_shipped_cycles_are_what_their_tool_writes():
    from hil_scripts.tools.make_cycles import HEADERS, csv_text
    from plant_emulator.cycle import CYCLES_DIR
    assert shipped_cycles() == sorted(HEADERS)
    for name in HEADERS:
        assert (CYCLES_DIR / f"{name}.csv").read_text() == csv_text(name), name


def test_nedc_has_the_regulations_totals():
    c = load_cycle("nedc")
    assert c.duration_s == 1180.0 and max(c.speed_kmh) == 120.0
    # UNECE R83: ECE-15 1.013 km (x4), EUDC 6.955 km; our trace within 0.2 %
    ece = DriveCycle("ece", c.time_s[:196], c.speed_kmh[:196])
    assert ece.duration_s == 195.0 and ece.distance_m == pytest.approx(1013.0, rel=2e-3)
    assert c.distance_m - 4 * ece.distance_m == pytest.approx(6955.0, rel=2e-3)
    assert "Regulation No. 83" in c.source


def test_urban_cycle_is_two_minutes_of_stop_and_go():
    c = load_cycle("urban")
    assert 100.0 <= c.duration_s <= 150.0
    stops = sum(1 for a, b in zip(c.speed_kmh, c.speed_kmh[1:]) if a > 0.0 and b == 0.0)
    assert stops >= 2 and c.speed_kmh[0] == 0.0 and c.speed_kmh[-1] == 0.0


def test_trace_is_linear_between_rows_and_held_beyond():
    c = parse_cycle("time_s,speed_kmh,grade_deg\n0,0,0\n10,36,2\n20,36,-1\n", "x.csv", "x")
    assert c.speed_kmh_at(5.0) == 18.0 and c.speed_kmh_at(25.0) == 36.0 and c.speed_kmh_at(-1.0) == 0.0
    assert c.grade_deg_at(15.0) == 0.5 and c.distance_m == pytest.approx(50.0 + 100.0)
    assert parse_cycle("# a comment\n\ntime_s,speed_kmh\n0,0\n1,1\n", "y.csv", "y").grade_deg is None


@pytest.mark.parametrize("text, says", [
    ("", "expected a header line 'time_s,speed_kmh[,grade_deg]', got none"),
    ("t,v\n0,0\n1,1\n", "line 1: expected the header 'time_s,speed_kmh[,grade_deg]', got 't,v'"),
    ("time_s,speed_kmh\n0,0\n", "expected at least 2 rows, got 1"),
    ("time_s,speed_kmh\n0,0\n1\n", "line 3: expected 2 values, got 1"),
    ("time_s,speed_kmh\n0,0\n1,fast\n", "line 3: expected speed_kmh a number in [0, 250], got 'fast'"),
    ("time_s,speed_kmh\n0,0\n1,-3\n", "line 3: expected speed_kmh a number in [0, 250], got '-3'"),
    ("time_s,speed_kmh\n0,0\n2,1\n2,3\n", "line 4: expected time_s above the line before's (2), got 2"),
    ("time_s,speed_kmh\n1,0\n2,1\n", "line 2: expected the first time_s 0, got 1"),
    ("time_s,speed_kmh,grade_deg\n0,0,0\n1,1,45\n", "line 3: expected grade_deg a number in [-30, 30], got '45'"),
])
def test_a_bad_cycle_file_is_one_line_naming_the_line(text, says):
    with pytest.raises(CycleError) as exc:
        parse_cycle(text, "c.csv", "c")
    sep = ": " if says.startswith("expected") else " "  # "c.csv: expected ..." or "c.csv line 3: ..."
    assert str(exc.value) == f"drive cycle c.csv{sep}{says}"
    assert "\n" not in str(exc.value)


def test_an_unknown_cycle_names_the_shipped_ones():
    with pytest.raises(CycleError, match=r"drive cycle nope: no such file, and not a shipped cycle \(nedc, urban\)"):
        load_cycle("nope")


# --- the driver model ----------------------------------------------------------------------
def _trace(*rows):
    return DriveCycle("t", tuple(float(r[0]) for r in rows), tuple(float(r[1]) for r in rows))


def test_driver_holds_the_car_at_a_standstill_and_releases_when_the_trace_moves():
    d = DriverModel(DriverModelParams(), _trace((0, 0), (5, 0), (10, 20)))
    for k in range(400):
        pedal, brake = d.step(k * DRIVER_PERIOD_S, 0.0)
    assert pedal == 0.0 and brake == DriverModelParams().hold_brake_bar  # 4 s: still standing
    for k in range(400, 600):
        pedal, brake = d.step(k * DRIVER_PERIOD_S, 0.0)
    assert brake == 0.0 and pedal > 10.0  # at 6 s the trace is at 4 km/h: pedal, no brake


def test_driver_brakes_for_a_deceleration_and_moves_at_bounded_rates():
    p = DriverModelParams()
    d = DriverModel(p, _trace((0, 50), (10, 50), (20, 0)))
    out = [d.step(k * DRIVER_PERIOD_S, d.cycle.speed_kmh_at(k * DRIVER_PERIOD_S)) for k in range(1500)]
    pedal, brake = np.array(out).T
    assert pedal[900] > 0.0 and brake[900] == 0.0  # cruising at 50: some pedal for the road load
    assert brake[1200] > 2.0 and pedal[1200] == 0.0  # 5 km/h/s down: the brake, not the engine's drag
    assert np.abs(np.diff(pedal)).max() <= p.pedal_rate_pct_per_s * DRIVER_PERIOD_S + 1e-9
    assert np.abs(np.diff(brake)).max() <= p.brake_rate_bar_per_s * DRIVER_PERIOD_S + 1e-9


def test_driver_integral_does_not_wind_up_at_full_pedal():
    d = DriverModel(DriverModelParams(), _trace((0, 100), (100, 100)))
    for k in range(3000):  # 30 s at 0 km/h against a trace at 100: full pedal all along
        d.step(k * DRIVER_PERIOD_S, 0.0)
    assert d.s.pedal_pct == 100.0 and d.s.integral_kmh_s == 0.0
    pedal = [d.step((3000 + k) * DRIVER_PERIOD_S, 101.0)[0] for k in range(100)]
    assert pedal[-1] < 50.0  # 1 km/h too fast: off the pedal within a second, no stored windup


# --- the plant it drives -------------------------------------------------------------------
def test_cycle_plant_looks_every_10_ms_and_takes_the_grade():
    c = DriveCycle("g", (0.0, 10.0), (0.0, 0.0), (0.0, 5.0))
    plant = CyclePlant(load_scenario("nominal"), c)
    looks = []
    for _ in range(100):
        t0 = plant.driver.s.t_s
        plant.step_raw(1.0, 0.0)
        if plant.driver.s.t_s != t0:
            looks.append(round(plant.driver.s.t_s, 6))
    assert looks == [round(0.01 * k, 6) for k in range(1, 11)]
    s = plant.arrays.s[0]
    grade = math.radians(0.05)  # at 0.1 s of a 0 -> 5 deg ramp over 10 s
    assert s["fgrade_v"] == pytest.approx(plant.arrays.k["mg"][0] * math.sin(grade), rel=1e-12)
    assert plant.y[Y.brake_pressure_bar] == DriverModelParams().hold_brake_bar


def test_cycle_plant_follows_a_launch_in_first_gear_within_1_kmh():
    c = _trace((0, 0), (2, 0), (10, 30), (20, 30))
    plant = CyclePlant(load_scenario("nominal"), c)
    err = []
    for k in range(20000):
        plant.step_raw(1.0, 0.0)  # 1st gear held (brake A applied), no TCU
        if k >= 3000:  # after the launch's first second
            err.append(c.speed_kmh_at(plant.t_s) - plant.arrays.s["v"][0] * 3.6)
    err = np.array(err)
    assert np.sqrt(np.mean(err ** 2)) < 1.0 and np.abs(err).max() < 2.5, (np.sqrt(np.mean(err ** 2)), np.abs(err).max())


def test_the_urban_cycles_launch_with_the_tcu_in_the_loop():
    """The plant drives the first 20 s of the urban cycle with the TCU on its DRIVER_Demand
    frames (the in-memory lockstep rig of the diagnostics tests): the schedule asks for 2nd
    on the way, the shift completes, and the speed stays on the trace."""
    from tcu import core as tcore

    from .uds_rig import Rig
    cycle = load_cycle("urban")
    plant = CyclePlant(load_scenario("nominal"), cycle)
    rig = Rig(plant=plant, driver=True, diagnostics=False, after_shift_s=-1, max_duration_s=20.0)
    err, gears = [], set()
    while rig.step():
        err.append(cycle.speed_kmh_at(rig.k * 1e-3) - plant.arrays.s["v"][0] * 3.6)
        gears.add(int(rig.node.logic.out[0][tcore.O.current_gear]))
    err = np.array(err)
    assert gears == {1, 2} and rig.node.shift_completed
    assert np.sqrt(np.mean(err ** 2)) < 2.0 and np.abs(err).max() < 4.0, (np.sqrt(np.mean(err ** 2)), np.abs(err).max())


@pytest.mark.parametrize("second_pedal, events", [(22.0, 1), (80.0, 0)])
def test_hunting_is_a_change_undone_on_a_steady_pedal(second_pedal, events):
    """The summary's hunting_events as the schedule's guard means it: up at 1.0-1.5 s and down
    again at 2.0-2.5 s (within the 3 s window) is hunting when the pedal at the second start is
    within the 10 % band of the first's (20 -> 22 %), not when the driver floored it (80 %)."""
    from hil_scripts.results.cycle import cycle_figures
    n = 5000
    t = np.arange(n) * 1e-3
    gear = np.where((t >= 1.5) & (t < 2.5), 2, 1).astype(float)
    phase = np.where(((t >= 1.0) & (t < 1.5)) | ((t >= 2.0) & (t < 2.5)), 3, 0).astype(float)
    pedal = np.where(t < 1.9, 20.0, second_pedal)
    tcu = {"gear": gear, "phase": phase, "t_s": t, "shift_type": np.zeros(n), "requested_gear": gear}
    plant = {"step": np.arange(n), "vehicle_speed_m_s": np.full(n, 5.0), "pedal_pct": pedal}
    cycle = parse_cycle("time_s,speed_kmh\n0,18\n5,18\n", "flat.csv", "flat")
    got = cycle_figures(cycle, tcu, plant, 3.0, 10.0)
    assert got["gear_changes"] == 2 and got["hunting_events"] == events
