"""The robustness mechanisms of the shift, each on a sweep case it was built for
(scenario files the sweep wrote, under tests/data/), and each shown to matter: switched
off by calibration, the same case tracks worse or fails. Simulated time only, deterministic.

- closed-loop torque phase (flare adder): weak valve x0.89, spring x1.28, 5 ms dead time ->
  clutch B under-filled at the hand-over, the engine flares as brake A lets go (8.1 rad/s
  with the adder, 16.0 without);
- start slip rate without the flare: slow valve (tau 34 ms, 5.9 ms dead time), mu x0.85,
  turbine inertia 0.103 -> B lags, A slips backwards at the end of the torque phase and its
  rebound would set the cubic's start rate (14.5 rad/s with the flare taken out, 20.7 without);
- limit-cycle guard: fast strong valve (tau 17 ms, gain x1.14) with 4.6 ms dead time -> the
  pressure loop rings unless kappa2 is lowered (6.0 rad/s with the guard, 20.9 without);
- input-gain adaptation: weak valve x0.85 with mu x0.89 (and a slow valve, tau 28 ms) -> the
  torque per ampere is ~0.76 of the design model's, the pressure loop lags its demand and the
  outer loop rings slowly; dividing the current by the estimated gain takes it out.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from hil_scripts.metrics import summarize
from hil_scripts.closed_loop import simulate
from hil_scripts.sweep import verdict
from plant_emulator import load_scenario
from tcu.calibration import load_calibration
from tcu.phases import ShiftPhase

DATA = Path(__file__).parent / "data"


def run(scenario: str, **overrides):
    cal = load_calibration().replace(**overrides) if overrides else load_calibration()
    return summarize(simulate(load_scenario(DATA / scenario), cal, "ofb-int"))


def test_flare_adder_rescues_an_underfilled_handover():
    on = run("sweep_weak_fill_seed1.toml")
    off = run("sweep_weak_fill_seed1.toml", shift={"flare_integral_kpa_per_rad": 0.0, "flare_proportional_kpa_s_per_rad": 0.0})
    assert verdict(on) == [], on
    assert off["max_abs_slip_error_rad_s"] > on["max_abs_slip_error_rad_s"] + 2.0, (on, off)


def test_start_rate_ignores_a_flare_rebound():
    on = run("sweep_flare_rebound.toml")
    off = run("sweep_flare_rebound.toml", reference={"start_rate_without_flare": False})
    assert verdict(on) == [], on
    assert verdict(off) != [] and off["max_abs_slip_error_rad_s"] > on["max_abs_slip_error_rad_s"] + 3.0, (on, off)


def test_guard_stops_the_dead_time_limit_cycle():
    on = run("sweep_dead_time_fast_valve.toml")
    off = run("sweep_dead_time_fast_valve.toml", slip_controller={"oscillation_threshold_a": 0.0})
    assert verdict(on) == [], on
    assert verdict(off) != [] and off["max_abs_slip_error_rad_s"] > 1.5 * on["max_abs_slip_error_rad_s"], (on, off)


def test_guard_floor_leaves_the_pressure_loop_fast_enough():
    # sweep 1/259 (dead time 5.6 ms): the guard fires; detuned down to 0.4, the pressure
    # loop cannot take back the overshoot the ring left (17.6 rad/s); the floor 0.55 does (14.5)
    on = run("sweep_guard_floor_seed1.toml")
    deep = run("sweep_guard_floor_seed1.toml", slip_controller={"detune_min": 0.4})
    params = load_scenario(DATA / "sweep_guard_floor_seed1.toml")
    assert min_gain_scale(params) == pytest.approx(0.55)
    # sf and ofb (no integral) keep the deeper floor, which passes more of their sweep cases
    assert min_gain_scale(params, "ofb") == pytest.approx(0.4)
    assert verdict(on) == [], on
    assert verdict(deep) != [] and deep["max_abs_slip_error_rad_s"] > on["max_abs_slip_error_rad_s"] + 2.0, (on, deep)


def test_input_gain_adaptation_takes_out_a_weak_valve_with_low_mu():
    # sweep 101/936 (a held-out seed: the tuner never ran it)
    on = run("sweep_weak_valve_low_mu_seed101.toml")
    off = run("sweep_weak_valve_low_mu_seed101.toml", slip_controller={"gain_adaptation": False})
    assert verdict(on) == [], on
    assert verdict(off) != [] and off["max_abs_slip_error_rad_s"] > on["max_abs_slip_error_rad_s"] + 3.0, (on, off)


def min_gain_scale(params, controller="ofb-int") -> float:
    """Smallest kappa2 factor the guard applied in the inertia phase of one shift."""
    rec = simulate(params, load_calibration(), controller)
    inertia = rec["phase"] == ShiftPhase.INERTIA
    return float(rec["loop_gain_scale"][inertia].min()) if inertia.any() else 1.0


@pytest.mark.parametrize("scenario, fires", [("nominal", False), ("heavy", False), ("light", False),
                                             (DATA / "sweep_dead_time_fast_valve.toml", True)])
def test_guard_fires_only_on_a_limit_cycle(scenario, fires):
    s = min_gain_scale(load_scenario(scenario))
    assert (s < 0.95) is fires, s
