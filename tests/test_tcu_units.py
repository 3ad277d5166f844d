"""Unit tests of the TCU's pure pieces: tables, reference, observer, control law, calibration."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcu.calibration import Calibration, CalibrationError, load_calibration
from tcu.design_model import DesignModel
from tcu.gain_conditions import check_gain_conditions
from tcu.observer import PressureObserver
from tcu.reference import SlipReference
from tcu.slip_controller import SlipController
from tcu.tables import Table1D
from tests.design_plant import DesignPlant, DesignState

CAL = Calibration()
MODEL = DesignModel.from_calibration(CAL)


# --- lookup tables -----------------------------------------------------------------------
def test_table_at_and_beyond_breakpoints():
    t = Table1D((0.0, 100.0, 400.0), (0.11, 0.12, 0.14), "mu")
    assert t(0.0) == 0.11 and t(100.0) == 0.12 and t(400.0) == 0.14  # at breakpoints
    assert t(-50.0) == 0.11 and t(1e6) == 0.14  # clamped beyond
    assert t(250.0) == pytest.approx(0.13)  # linear between
    arr = t(np.array([-1.0, 0.0, 50.0, 400.0, 500.0]))
    np.testing.assert_allclose(arr, [0.11, 0.11, 0.115, 0.14, 0.14])


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_table_scalar_matches_numpy(x):
    t = MODEL.k_factor
    assert t(x) == pytest.approx(float(np.interp(x, t.x, t.y)), rel=1e-12, abs=1e-12)


def test_table_rejects_bad_breakpoints():
    with pytest.raises(ValueError, match="strictly increasing"):
        Table1D((0.0, 2.0, 1.0), (1.0, 2.0, 3.0), "bad")
    with pytest.raises(ValueError, match="2 values"):
        Table1D((0.0, 1.0, 2.0), (1.0, 2.0), "bad")


# --- reference -------------------------------------------------------------------------
@settings(max_examples=60)
@given(st.floats(20.0, 500.0), st.floats(-300.0, 300.0), st.floats(0.2, 0.8))
def test_reference_boundary_conditions(x0, v0, T):
    r = SlipReference(T)
    r.start(x0, v0)
    x, dx, _ = r.evaluate(0.0)
    assert x == pytest.approx(x0) and dx == pytest.approx(v0)
    x, dx, _ = r.evaluate(T)
    assert x == pytest.approx(0.0, abs=1e-9 * x0) and dx == pytest.approx(0.0, abs=1e-9 * (abs(v0) + x0 / T))
    assert r.evaluate(T + 0.1)[:2] == (0.0, 0.0)  # holds at zero after the end


def test_reference_derivative_is_consistent():
    r = SlipReference(0.4)
    r.start(300.0, 50.0)
    h = 1e-6
    for s in (0.05, 0.2, 0.35):
        num = (r.evaluate(s + h)[0] - r.evaluate(s - h)[0]) / (2 * h)
        assert r.evaluate(s)[1] == pytest.approx(num, rel=1e-6)


# --- observer on the design model -------------------------------------------------------
def _design_plant(slip=120.0, we=330.0, wt=320.0):
    tt = MODEL.turbine_torque_nm(we, wt)
    p0 = CAL.clutch_b.kiss_pressure_kpa + tt / CAL.clutch_b.torque_per_kpa_nm(MODEL.mu_of_slip(slip))
    return DesignPlant(MODEL, we, DesignState(wt, wt - slip, p0), CAL.valve.gain_kpa_per_a, CAL.valve.tau_cv_s)


def _measure(s):
    mu = MODEL.mu_of_slip(s.slip)
    return mu, MODEL.turbine_torque_nm(330.0, s.turbine_speed_rad_s), MODEL.load_torque_nm(s.output_speed_rad_s)


def test_observer_converges_on_design_model():
    """From a 150 kPa initial error the exact-discretized observer is within 2 kPa of the
    true pressure after 3 samples and stays there while the pressure ramps ~3000 kPa/s."""
    plant = _design_plant()
    obs = PressureObserver(MODEL, CAL.observer.l1, CAL.observer.l2, 0.001)
    obs.reset(plant.s.pressure_kpa - 150.0)
    obs.engage()
    u_prev = 0.0
    errs = []
    for k in range(200):
        s = plant.s
        mu, tt, tl = _measure(s)
        z = obs.update(s.turbine_speed_rad_s, s.slip, mu, tt, tl, u_prev)
        errs.append(abs(z - s.pressure_kpa))
        u = 0.15 + 0.2 * k / 200  # open-loop ramp of the valve current
        plant.step(u, 0.001)
        u_prev = u
    assert max(errs[3:]) < 2.0, max(errs[3:])


def test_naive_euler_observer_would_diverge():
    """Why the exact solution: |1 - lambda T| of forward Euler with the paper's L is >> 1."""
    g1, g2 = MODEL.g1_g2(0.12)
    lam = CAL.observer.l1 * g1 + CAL.observer.l2 * g2 - MODEL.a22_per_s
    assert abs(1.0 - lam * 0.001) > 10.0


PAPER_GAINS = Path(__file__).resolve().parents[1] / "tcu" / "calibration" / "paper_gains.toml"


def test_gain_conditions_report_paper_inconsistency():
    conds = {c.name: c for c in check_gain_conditions(load_calibration(PAPER_GAINS))}
    assert not conds["kappa5 = kappa2 - kappa1 > 0"].holds  # kappa5 = 15 - 82 < 0
    assert not conds["offset bound (a2+k2)^2/(4 k1 (k2-k1)) >= 0"].holds
    assert conds["observer pole A22 - L G(y) < 0 (max over mu table)"].holds
    assert 3e4 < -conds["observer pole A22 - L G(y) < 0 (max over mu table)"].value < 6e4


# --- control law: Lyapunov on the design model ------------------------------------------
def _lyapunov_run(law, steps=3000, T=1e-4):
    """Hold a constant reference from an initial error; return V = h chi^2/2 + e1^2/2 + e2^2/2."""
    plant = _design_plant(slip=140.0)
    # The paper's gains; the argument holds for any positive ones, but the DSC filter's
    # approximation of x2d' must stay small against kappa2 for V to fall monotonically.
    ctl = SlipController(a1=MODEL.a1, a2_per_s=MODEL.a22_per_s, b22=MODEL.b2_kpa_per_a_s, kappa1_per_s=82.0,
                         kappa2_per_s=15.0, h_per_s2=1000.0, tau2_s=2e-4, sample_s=T,
                         u_min_a=-10.0, u_max_a=10.0, x2_max_kpa=5000.0, integral=True)
    x1d = 120.0
    vs = []
    for _ in range(steps):
        s = plant.s
        mu, tt, tl = _measure(s)
        _, f2 = MODEL.f1_f2(s.slip, mu, tt, tl)
        u = law(ctl, s.slip, x1d, mu, f2, s.pressure_kpa)
        tm = ctl.terms
        vs.append(0.5 * ctl.h * tm.chi ** 2 + 0.5 * tm.e1 ** 2 + 0.5 * tm.e2 ** 2)
        plant.step(u, T, substeps=2)
    return np.array(vs)


def _derived(ctl, x1, x1d, mu, f2, x2):
    return ctl.step(x1, x1d, 0.0, mu, f2, x2)


def _printed_eq27(ctl, x1, x1d, mu, f2, x2):
    ctl.step(x1, x1d, 0.0, mu, f2, x2)  # for the terms (e1, e2, x2d, chi)
    tm = ctl.terms
    a1mu = ctl.a1 * mu
    return (-ctl.k2 * (x2 - tm.x2d_kpa) - (a1mu * tm.e1 - ctl.a2 * x2 + tm.x2d_dot_kpa_s)) / ctl.b22


def test_lyapunov_decreases_with_derived_law():
    v = _lyapunov_run(_derived)
    # After the DSC filter's first few time constants (its x2d' is an approximation),
    # V never increases by more than rounding and ends well below its start.
    # Until V has fallen five orders of magnitude (below that the DSC approximation and
    # the 0.1 ms sampling set a floor).
    live = v[20:][v[20:] > 1e-5 * v[20]]
    dv = np.diff(live)
    assert len(live) > 100 and np.all(dv <= 1e-9 * live[:-1]), dv.max()
    assert v[-1] < 0.05 * v[20]


def test_printed_eq27_does_not_converge():
    v = _lyapunov_run(_printed_eq27)
    assert v[-1] > 0.5 * v[20]  # the sign error leaves a large persistent error


# --- calibration files ------------------------------------------------------------------
def test_shipped_calibrations_load():
    cal = load_calibration()
    assert (cal.observer.l1, cal.observer.l2) == (-1607.0, -2689.0)  # the paper's L
    assert dataclasses.replace(cal, source="") == dataclasses.replace(Calibration(), source="")  # file == dataclass defaults
    paper = load_calibration(PAPER_GAINS)
    assert (paper.slip_controller.kappa1_per_s, paper.slip_controller.kappa2_per_s, paper.slip_controller.h_per_s2) == (82.0, 15.0, 1000.0)
    assert paper.slip_controller.oscillation_threshold_a == 0.0  # the paper's law, no guard
    # the shipped gains satisfy the conditions the paper's own choice violates
    assert all(c.holds for c in check_gain_conditions(cal))


@pytest.mark.parametrize("text, match", [
    ("[observer]\nl3 = 1.0\n", r"unknown key 'observer.l3'"),
    ("[observers]\nl1 = 1.0\n", r"unknown section \[observers\]"),
    ("[slip_controller]\nkappa1_per_s = 'fast'\n", r"'slip_controller.kappa1_per_s' must be a number, got 'fast'"),
    ("[clutch_b]\nmu_slip_rad_s = [0.0, 50.0, 200.0, 100.0, 300.0, 400.0]\n", "strictly increasing"),
    ("[clutch_b]\nmu_slip_rad_s = [0.0, 100.0, 200.0, 300.0, 400.0]\n", "5 breakpoints but 6 values"),
    ("[reference]\nduration_s = -0.4\n", r"'reference.duration_s' must be > 0"),
    ("[reference\nduration_s = 0.4\n", "not valid TOML"),
])
def test_bad_calibration_rejected_with_one_line(tmp_path: Path, text, match):
    p = tmp_path / "cal.toml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match) as ei:
        load_calibration(p)
    assert "\n" not in str(ei.value) and str(p) in str(ei.value)


def test_missing_calibration_file(tmp_path):
    with pytest.raises(CalibrationError, match="no such file"):
        load_calibration(tmp_path / "nope.toml")


def test_partial_calibration_keeps_defaults(tmp_path):
    p = tmp_path / "cal.toml"
    p.write_text("[slip_controller]\nkappa1_per_s = 60\n")
    cal = load_calibration(p)
    assert cal.slip_controller.kappa1_per_s == 60.0
    assert cal.slip_controller.kappa2_per_s == Calibration().slip_controller.kappa2_per_s
    assert math.isclose(cal.valve.tau_cv_s, 0.02)


def test_shift_phase_values_match_the_dbc():
    from dbc import load_database
    from tcu.phases import ShiftPhase
    sig = load_database().get_message_by_name("TCU_Status").get_signal_by_name("ShiftPhase")
    assert {int(k): str(v) for k, v in sig.choices.items()} == {int(p): p.name.lower() for p in ShiftPhase}
