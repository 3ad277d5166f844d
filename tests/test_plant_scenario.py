"""Scenario loading and parameter tables (plant_emulator.scenario / params / core tables)."""
from __future__ import annotations

import math

import numpy as np
import pytest

import plant_emulator as pe
from plant_emulator import ScenarioError, load_scenario
from plant_emulator import core
from plant_emulator.params import PlantParams, validate

CONTRACT = {
    "nominal": (1.00, 1.00, 1500.0, 0.0, 0.06),
    "heavy": (1.15, 1.15, 2000.0, 5.0, 0.10),
    "light": (0.85, 0.85, 1200.0, 5.0, 0.03),
}
MISMATCH = {"valve_b.gain_scale": 1.08, "valve_b.tau_s": 0.025, "valve_b.dead_time_s": 0.003,
            "clutch_b.mu_scale": 0.95, "clutch_b.spring_force_scale": 1.20}


def test_list_scenarios():
    assert pe.list_scenarios()[:3] == ["nominal", "heavy", "light"]


@pytest.mark.parametrize("name", list(CONTRACT))
def test_shipped_scenarios_contract_values(name):
    p = load_scenario(name)
    assert isinstance(p, PlantParams) and p.name == name
    keys = ("engine.torque_scale", "torque_converter.capacity_scale", "vehicle.mass_kg",
            "road.grade_deg", "driveline.turbine_inertia_kg_m2")
    for key, val in zip(keys, CONTRACT[name]):
        assert p.get(key) == pytest.approx(val, abs=0), key
    for key, val in MISMATCH.items():
        assert p.get(key) == pytest.approx(val, abs=0), key
    # the other mismatch-style keys exist (nominal values)
    for key in ("valve_a.gain_scale", "valve_a.tau_s", "valve_a.dead_time_s",
                "brake_a.mu_scale", "brake_a.spring_force_scale"):
        assert isinstance(p.get(key), float)
    assert validate(p) == []


def test_defaults_are_design_nominal_without_mismatch():
    p = PlantParams()
    assert validate(p) == []
    assert (p.valve_b.gain_scale, p.valve_b.tau_s, p.valve_b.dead_time_s) == (1.0, 0.02, 0.0)
    assert p.clutch_b.mu_scale == 1.0 and p.clutch_b.spring_force_scale == 1.0
    assert p.integration.substeps == 10
    assert (p.driver.launch_delay_s, p.driver.throttle_pct, p.driver.throttle_ramp_s) == (0.2, 90.0, 0.15)


def _write(tmp_path, text, name="x.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_overrides_and_tables(tmp_path):
    f = _write(tmp_path, """
name = "mine"
[vehicle]
mass_kg = 1800
[clutch_b]
mu_slip_rad_s = [0, 100, 400]
mu = [0.1, 0.12, 0.15]
[integration]
substeps = 20
""")
    p = load_scenario(f)
    assert p.name == "mine"
    assert p.vehicle.mass_kg == 1800.0 and isinstance(p.vehicle.mass_kg, float)
    assert p.clutch_b.mu == (0.1, 0.12, 0.15)
    assert p.integration.substeps == 20
    assert p.engine == PlantParams().engine     # untouched sections keep defaults
    assert load_scenario(str(f)) == p           # str path works too


def _err(tmp_path, text):
    f = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(f)
    msg = str(ei.value)
    assert "\n" not in msg and str(f) in msg
    return msg


def test_unknown_key(tmp_path):
    msg = _err(tmp_path, "[vehicle]\nmas_kg = 1500\n")
    assert "unknown key 'vehicle.mas_kg'" in msg and "mass_kg" in msg


def test_unknown_section(tmp_path):
    msg = _err(tmp_path, "[vehicel]\nmass_kg = 1500\n")
    assert "[vehicel]" in msg and "vehicle" in msg


def test_wrong_type(tmp_path):
    msg = _err(tmp_path, "[vehicle]\nmass_kg = 'heavy'\n")
    assert "'vehicle.mass_kg' must be a positive number, got 'heavy'" in msg
    msg = _err(tmp_path, "[vehicle]\nmass_kg = -3\n")
    assert "'vehicle.mass_kg' must be a positive number, got -3" in msg
    msg = _err(tmp_path, "[integration]\nsubsteps = 2.5\n")
    assert "'integration.substeps' must be a positive integer" in msg
    msg = _err(tmp_path, "[road]\ngrade_deg = true\n")
    assert "'road.grade_deg'" in msg
    msg = _err(tmp_path, "vehicle = 3\n")
    assert "'vehicle' must be a table" in msg


def test_bad_tables(tmp_path):
    msg = _err(tmp_path, "[clutch_b]\nmu_slip_rad_s = [0, 200, 100, 400, 500, 600]\n")
    assert "'clutch_b.mu_slip_rad_s'" in msg and "strictly increasing" in msg
    msg = _err(tmp_path, "[clutch_b]\nmu = [0.1, 0.2]\n")
    assert "'clutch_b.mu'" in msg and "as many values" in msg
    msg = _err(tmp_path, "[engine]\nfull_load_torque_nm = 150\n")
    assert "'engine.full_load_torque_nm' must be an array of numbers" in msg
    msg = _err(tmp_path, "[engine]\nfull_load_torque_nm = [150, 'x']\n")
    assert "'engine.full_load_torque_nm'" in msg


def test_syntax_error_names_line(tmp_path):
    msg = _err(tmp_path, "[vehicle]\nmass_kg = 1500\nthis is not toml\n")
    assert "TOML syntax error" in msg and "line 3" in msg


def test_missing_file():
    with pytest.raises(ScenarioError) as ei:
        load_scenario("foo")
    assert str(ei.value) == ("scenario 'foo': no such shipped scenario (nominal, heavy, light) "
                             "and no file foo")
    with pytest.raises(ValueError):
        load_scenario("/nonexistent/dir/x.toml")


# ---------------------------------------------------------------------------- tables
TAB = ((0.0, 1.0, 3.0), (10.0, 20.0, 0.0))


@pytest.mark.parametrize("x,y", [(-5.0, 10.0), (0.0, 10.0), (0.5, 15.0), (1.0, 20.0),
                                 (2.0, 10.0), (3.0, 0.0), (99.0, 0.0)])
def test_table_interp_clamped_in_the_compiled_model(x, y):
    # two variants whose tables differ in length (the shorter one padded in the arrays)
    import dataclasses
    base = PlantParams()
    a = dataclasses.replace(base, clutch_b=dataclasses.replace(base.clutch_b, mu_slip_rad_s=TAB[0], mu=TAB[1]))
    b = dataclasses.replace(base, clutch_b=dataclasses.replace(base.clutch_b, mu_slip_rad_s=(0.0, 10.0, 20.0, 30.0),
                                                               mu=(10.0, 10.0, 10.0, 10.0)))
    arr = core.build([a, b])
    got = [core.lookup(arr.tx, arr.ty, arr.tsl, arr.tn, i, core.T_MUB, x) for i in (0, 1)]
    assert got[0] == pytest.approx(y, abs=1e-12) and got[1] == pytest.approx(10.0, abs=1e-12)
    assert np.interp(x, *TAB) == pytest.approx(y, abs=1e-12)


def test_shipped_tables_match_design_ranges():
    p = PlantParams()
    e, tc, b = p.engine, p.torque_converter, p.clutch_b
    assert e.full_load_speed_rpm[0] == 1000 and e.full_load_speed_rpm[-1] == 6500
    assert min(e.full_load_torque_nm) >= 150 and max(e.full_load_torque_nm) <= 198
    assert tc.k_factor_rad_s_per_sqrt_nm[0] == 16.5 and tc.k_factor_rad_s_per_sqrt_nm[-1] == 30.0
    assert tc.k_factor_sr[-1] == 0.94
    assert tc.torque_ratio[0] == 2.23 and tc.torque_ratio[-1] == 1.0
    # TC efficiency TR*SR <= 1 everywhere on the table
    for sr in np.linspace(0, 1, 101):
        assert np.interp(sr, tc.torque_ratio_sr, tc.torque_ratio) * sr <= 1.0 + 1e-12
    assert b.mu[0] == 0.110 and b.mu[-1] == 0.140 and b.mu_slip_rad_s[-1] == 400
    assert b.mu_static == 0.13
    assert math.isclose(p.brake_a.radius_m, 0.085) and p.brake_a.piston_area_m2 == 0.011
