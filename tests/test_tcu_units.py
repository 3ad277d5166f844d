"""Unit tests of the TCU's pure pieces: tables, reference, observer, control law, calibration.
The observer, reference and law are the compiled functions the logic runs (tcu.core),
called one at a time on a one-row set of the logic's arrays."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcu import core, observer, reference, slip_controller
from tcu.calibration import Calibration, CalibrationError, load_calibration
from tcu.design_model import DesignModel
from tcu.gain_conditions import check_gain_conditions
from tcu.phases import ControllerKind
from tcu.tables import Table1D
from tests.design_plant import DesignPlant, DesignState

CAL = Calibration()
MODEL = DesignModel.from_calibration(CAL)


def arrays(**constants):
    """The logic's arrays for one ofb-int TCU, some constants replaced."""
    a = core.build([CAL], [ControllerKind.OFB_INT])
    for k, v in constants.items():
        a.c[k][0] = v
    return a


# --- lookup tables -----------------------------------------------------------------------
def test_table_at_and_beyond_breakpoints():
    t = Table1D((0.0, 100.0, 400.0), (0.11, 0.12, 0.14), "mu")
    assert t(0.0) == 0.11 and t(100.0) == 0.12 and t(400.0) == 0.14  # at breakpoints
    assert t(-50.0) == 0.11 and t(1e6) == 0.14  # clamped beyond
    assert t(250.0) == pytest.approx(0.13)  # linear between
    arr = t(np.array([-1.0, 0.0, 50.0, 400.0, 500.0]))
    np.testing.assert_allclose(arr, [0.11, 0.11, 0.115, 0.14, 0.14])


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_compiled_table_matches_numpy(x):
    a = arrays()
    t = MODEL.k_factor
    got = core.lookup(a.tx, a.ty, a.tn, 0, core.T_KF, x)
    assert got == pytest.approx(float(np.interp(x, t.x, t.y)), rel=1e-12, abs=1e-12)


def test_table_rejects_bad_breakpoints():
    with pytest.raises(ValueError, match="strictly increasing"):
        Table1D((0.0, 2.0, 1.0), (1.0, 2.0, 3.0), "bad")
    with pytest.raises(ValueError, match="2 values"):
        Table1D((0.0, 1.0, 2.0), (1.0, 2.0), "bad")


# --- reference -------------------------------------------------------------------------
@settings(max_examples=60)
@given(st.floats(20.0, 500.0), st.floats(-300.0, 300.0), st.floats(0.2, 0.8))
def test_reference_boundary_conditions(x0, v0, T):
    a = arrays(ref_duration=T)
    reference.start_at(a.c, a.s, 0, x0, v0, T)

    def r(t):
        return reference.evaluate_at(a.c, a.s, 0, t)
    x, dx, _ = r(0.0)
    assert x == pytest.approx(x0) and dx == pytest.approx(v0)
    # just before the end (at T itself the reference is over: zero by definition)
    x, dx, _ = r(T * (1 - 1e-12))
    assert x == pytest.approx(0.0, abs=1e-9 * x0) and dx == pytest.approx(0.0, abs=1e-9 * (abs(v0) + x0 / T))
    assert r(T)[:2] == (0.0, 0.0) and r(T + 0.1)[:2] == (0.0, 0.0)  # holds at zero after the end


def test_reference_derivative_is_consistent():
    a = arrays(ref_duration=0.4)
    reference.start_at(a.c, a.s, 0, 300.0, 50.0, 0.4)
    h = 1e-6
    for s in (0.05, 0.2, 0.35):
        ev = lambda t: reference.evaluate_at(a.c, a.s, 0, t)  # noqa: E731
        num = (ev(s + h)[0] - ev(s - h)[0]) / (2 * h)
        assert ev(s)[1] == pytest.approx(num, rel=1e-6)
        num2 = (ev(s + h)[1] - ev(s - h)[1]) / (2 * h)
        assert ev(s)[2] == pytest.approx(num2, rel=1e-5)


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
    a = arrays()
    a.s["z_hat"][0] = plant.s.pressure_kpa - 150.0
    a.s["engaged"][0] = 1
    u_prev = 0.0
    errs = []
    for k in range(200):
        s = plant.s
        mu, tt, tl = _measure(s)
        z = observer.update_at(a.c, a.s, 0, s.turbine_speed_rad_s, s.slip, mu, tt, tl, u_prev)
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
    a = arrays(k1=82.0, k2=15.0, h=1000.0, tau2=2e-4, T=T, alpha=1.0 - math.exp(-T / 2e-4),
               u_min=-10.0, u_max=10.0, x2_max=5000.0)
    x1d = 120.0
    vs = []
    for _ in range(steps):
        s = plant.s
        mu, tt, tl = _measure(s)
        _, f2 = MODEL.f1_f2(s.slip, mu, tt, tl)
        u = law(a, s.slip, x1d, mu, f2, s.pressure_kpa)
        st_ = a.s[0]
        vs.append(0.5 * a.c["h"][0] * st_["chi_t"] ** 2 + 0.5 * st_["e1"] ** 2 + 0.5 * st_["e2"] ** 2)
        plant.step(u, T, substeps=2)
    return np.array(vs)


def _derived(a, x1, x1d, mu, f2, x2):
    return slip_controller.law_at(a.c, a.s, 0, x1, x1d, 0.0, mu, f2, x2, 1.0)


def _printed_eq27(a, x1, x1d, mu, f2, x2):
    slip_controller.law_at(a.c, a.s, 0, x1, x1d, 0.0, mu, f2, x2, 1.0)  # for the terms (e1, e2, x2d, chi)
    c, tm = a.c[0], a.s[0]
    a1mu = c["a1"] * mu
    return (-c["k2"] * (x2 - tm["x2d_t"]) - (a1mu * tm["e1"] - c["a22"] * x2 + tm["x2d_dot"])) / c["b2"]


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


def test_the_shipped_file_restates_the_built_in_defaults():
    """A calibration file is applied on top of Calibration()'s defaults, and the shipped file
    (the tuner's output) lists every key: the two must agree, or a partial file would start
    from other values than the shipped one."""
    shipped = load_calibration()
    assert shipped == dataclasses.replace(Calibration(), source=shipped.source)
