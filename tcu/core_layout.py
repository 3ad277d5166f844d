"""The TCU's compiled logic's data layout: the phase, controller and shift-type numbers it
compiles in, the table slots, the input and output columns, the constants and state
records' fields, and ``constants``, which turns a calibration, a controller kind and a shift
schedule into a variant's constants (plain Python). tcu.core builds the arrays from these
and runs the logic on them; the names here are re-exported there.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .calibration import Calibration
from .design_model import DesignModel
from .phases import ControllerKind, ShiftPhase, ShiftType
from .shift_schedule import ShiftSchedule, load_shift_schedule, schedule_constants

IDLE, FILL, TORQUE, INERTIA, LOCKUP, ABORT_RAMP, FAULT, ABORT_RETURN = (int(p) for p in ShiftPhase)
SF, OFB, OFB_INT = (int(k) for k in ControllerKind)
NO_SHIFT, POWER_ON_UP, POWER_OFF_UP, COAST_DOWN, POWER_ON_DOWN = (int(k) for k in (
    ShiftType.NONE, ShiftType.POWER_ON_UP, ShiftType.POWER_OFF_UP, ShiftType.COAST_DOWN, ShiftType.POWER_ON_DOWN))

# tables (T_DOWN: the shift schedule's downshift line)
T_MU, T_KF, T_TR, T_UP, T_DOWN = range(5)
N_TABLES = 5

# inputs, one row per variant
INPUT_FIELDS = ("t_s", "turbine_speed_rad_s", "clutch_b_slip_rad_s", "engine_speed_rad_s", "output_speed_rad_s",
                "throttle_pct", "engine_torque_nm", "pressure_b_kpa", "speeds_valid", "sample_age_s",
                # the driver's demand (DRIVER_Demand; selector as its DBC value, 3 = D) and its validity
                "pedal_pct", "brake_bar", "selector", "driver_valid")
I = NamedTuple("InputIndex", [(n, int) for n in INPUT_FIELDS])(*range(len(INPUT_FIELDS)))
# outputs, one row per variant (TcuOutputs' fields, phase and flags as numbers)
OUTPUT_FIELDS = ("valve_a_current_a", "valve_b_current_a", "current_gear", "target_gear", "shift_phase",
                 "slip_ref_rad_s", "slip_error_rad_s", "pressure_b_est_kpa", "pressure_b_des_kpa", "integral_state",
                 "fault_speed", "shift_inhibit", "shift_aborted", "loop_gain_scale",
                 # TCU_Status: the shift running and why (the DBC's ShiftType/ShiftReason values),
                 # the gear the schedule asks for
                 "shift_type", "shift_reason", "fault_driver", "requested_gear")
O = NamedTuple("OutputIndex", [(n, int) for n in OUTPUT_FIELDS])(*range(len(OUTPUT_FIELDS)))

_CONST_FLOATS = (
    "T", "gamma", "one_plus_gamma", "c11", "c13", "c14", "c21", "c23", "c24", "rna_b", "rn_fs_b", "a22", "b2",
    "a1", "mu_min", "final_drive", "wheel_radius", "road_const", "road_quad", "pump_exponent",
    "l1", "l2", "k1", "k2", "h", "tau2", "alpha", "u_min", "u_max", "x2_max", "ref_duration",
    "hold_a", "fast_fill_current", "fast_fill_s", "fill_s", "fill_hold_margin", "torque_phase_s", "overlap",
    "a_release_margin", "flare_threshold", "flare_integral", "flare_proportional", "lockup_slip", "lockup_ramp_s",
    "inertia_overrun_s", "valve_gain", "valve_phi", "kiss_b", "r_b", "n_b", "a_b", "kiss_a", "r_a", "n_a", "a_a",
    "mu_a_static", "osc_threshold", "osc_blank", "osc_a_hp", "osc_a_env", "detune_rate", "detune_floor",
    "adapt_forget", "adapt_min", "adapt_max", "adapt_blank", "adapt_prior", "age_max",
    # the shift schedule (tcu.shift_schedule.schedule_constants)
    "sc_min_gear_s", "sc_hunt_s", "sc_hunt_band", "sc_kick_pct", "sc_kick_rate", "sc_kick_release", "sc_kick_vmax",
    "sc_rate_tau", "sc_rate_alpha", "sc_power_on", "dn_gain", "sc_lift_rate", "po_ref_T", "po_fill_margin", "dn_band", "dn_wf_alpha",
    "po_fill_ramp", "po_bite", "po_fill_max", "sc_coast_lead", "sc_coast_margin", "sc_v_tau", "sc_v_alpha",
)
_CONST_INTS = ("adapt", "kind", "integral", "delay", "window", "predict", "without_flare", "handover_engine",
               "osc_reversals", "predict_age")
CONST_DTYPE = np.dtype([(n, np.float64) for n in _CONST_FLOATS] + [(n, np.int64) for n in _CONST_INTS])

_STATE_FLOATS = (
    "phase_t0", "u_a", "u_b", "ramp_from", "ramp_from2", "flare_int", "osc_lp", "osc_lp2", "osc_env", "gain_scale",
    "z_hat", "p_wt", "p_x1", "p_f1", "p_f2", "p_g1", "p_g2",
    "x0", "v0", "c2", "c3", "ref_T", "dn_wf", "po_xmax",
    "theta", "zm", "sxx", "sxy",
    "chi", "x2d", "e1", "e2", "x2_bar", "x2d_t", "x2d_dot", "chi_t", "u_raw", "u_t",
    "y_t", "y_wt", "y_x1", "y_t0", "y_wt0", "y_x10",
    "sc_pf", "sc_gear_t0", "sc_last_pedal", "sc_start_pedal", "sc_vf",
)
_STATE_INTS = ("gear", "target_gear", "phase", "shift_aborted", "lock_count", "engaged", "has_prev",
               "initialized", "frozen", "saturated", "uh_pos", "sh_start", "sh_count", "osc_sign", "osc_rev",
               "y_n", "shift_type", "sc_init", "sc_kick", "sc_shifted", "sc_last_dir", "sc_req", "sc_from_gear",
               "sc_reason")
STATE_DTYPE = np.dtype([(n, np.float64) for n in _STATE_FLOATS] + [(n, np.int64) for n in _STATE_INTS])


class TcuArrays(NamedTuple):
    """N TCU variants: constants, state, tables (x, y, length) and the two histories."""
    c: np.ndarray    # (N,) CONST_DTYPE
    s: np.ndarray    # (N,) STATE_DTYPE
    tx: np.ndarray   # (N, N_TABLES, L)
    ty: np.ndarray   # (N, N_TABLES, L)
    tn: np.ndarray   # (N, N_TABLES) int64
    uh: np.ndarray   # (N, delay + 1) valve-B commands, a ring (oldest at s.uh_pos)
    sh: np.ndarray   # (N, window + 1) slip for the start rate, a ring (s.sh_start, s.sh_count)

    def take(self, rows) -> "TcuArrays":
        return TcuArrays(*(a[rows] for a in self))


def default_schedule() -> ShiftSchedule:
    """The shipped shift schedule (loaded once)."""
    global _DEFAULT_SCHEDULE
    if _DEFAULT_SCHEDULE is None:
        _DEFAULT_SCHEDULE = load_shift_schedule()
    return _DEFAULT_SCHEDULE


_DEFAULT_SCHEDULE = None


def constants(cal: Calibration, kind: ControllerKind, schedule: ShiftSchedule | None = None) -> dict:
    """The constants record of one variant, as a dict (Python floats as the logic used them);
    the shift schedule's beside the calibration's (default: the shipped schedule)."""
    m = DesignModel.from_calibration(cal)
    sc, sh, v = cal.slip_controller, cal.shift, cal.valve
    T = cal.timing.sample_s
    integral = kind is ControllerKind.OFB_INT
    tau2 = sc.tau2_s if integral else sc.tau2_without_integral_s
    cb, ca = cal.clutch_b, cal.brake_a
    return dict(
        T=T, gamma=cal.design_model.gamma, one_plus_gamma=1.0 + cal.design_model.gamma,
        c11=m.c11, c13=m.c13, c14=m.c14, c21=m.c21, c23=m.c23, c24=m.c24, rna_b=m.rna_b_m3, rn_fs_b=m.rn_fs_b_nm,
        a22=m.a22_per_s, b2=m.b2_kpa_per_a_s, a1=m.a1, mu_min=m.mu_min, final_drive=m.final_drive_ratio,
        wheel_radius=m.wheel_radius_m, road_const=m.road_force_const_n, road_quad=m.road_force_quad_n_per_m2_s2,
        # (w_e / K)^2 with the exponent read at run time: a literal 2 would let the compiler
        # turn C pow() into w*w, which differs from it in the last bit now and then
        pump_exponent=2.0,
        l1=cal.observer.l1, l2=cal.observer.l2,
        k1=sc.kappa1_per_s if integral else sc.kappa1_without_integral_per_s,
        k2=sc.kappa2_per_s if integral else sc.kappa2_without_integral_per_s,
        h=sc.h_per_s2 if integral else 0.0, tau2=tau2, alpha=1.0 - math.exp(-T / tau2),
        u_min=v.current_min_a, u_max=v.current_max_a, x2_max=min(sc.pressure_des_max_kpa, v.line_pressure_kpa),
        ref_duration=cal.reference.duration_s,
        hold_a=sh.hold_a_current_a, fast_fill_current=sh.fast_fill_current_a, fast_fill_s=sh.fast_fill_s,
        fill_s=sh.fill_s, fill_hold_margin=sh.fill_hold_margin_kpa, torque_phase_s=sh.torque_phase_s,
        overlap=sh.b_torque_overlap, a_release_margin=sh.a_release_margin, flare_threshold=sh.flare_threshold_rad_s,
        flare_integral=sh.flare_integral_kpa_per_rad, flare_proportional=sh.flare_proportional_kpa_s_per_rad,
        lockup_slip=sh.lockup_slip_rad_s, lockup_ramp_s=sh.lockup_ramp_s, inertia_overrun_s=sh.inertia_overrun_s,
        valve_gain=v.gain_kpa_per_a, valve_phi=math.exp(-T / v.tau_cv_s),
        kiss_b=cb.kiss_pressure_kpa, r_b=cb.radius_m, n_b=cb.surfaces, a_b=cb.piston_area_m2,
        kiss_a=ca.kiss_pressure_kpa, r_a=ca.radius_m, n_a=ca.surfaces, a_a=ca.piston_area_m2,
        mu_a_static=ca.mu_static,
        osc_threshold=sc.oscillation_threshold_a, osc_blank=sc.oscillation_blank_s,
        osc_a_hp=1.0 - math.exp(-sc.oscillation_highpass_rad_s * T),
        osc_a_env=1.0 - math.exp(-sc.oscillation_envelope_rad_s * T),
        detune_rate=sc.detune_rate_per_s, detune_floor=sc.detune_min if integral else sc.detune_min_without_integral,
        adapt=int(sc.gain_adaptation and integral),
        adapt_forget=math.exp(-T / sc.gain_adaptation_time_s), adapt_min=sc.gain_adaptation_min,
        adapt_max=sc.gain_adaptation_max, adapt_blank=sc.gain_adaptation_blank_s,
        adapt_prior=sc.gain_adaptation_prior_s / T,
        # the commands in flight: the bus delay, plus (ofb-int) the valve dead time it assumes
        kind=int(kind), integral=int(integral),
        delay=cal.timing.actuation_delay_samples + (sc.predict_valve_dead_time_samples if integral else 0),
        window=max(1, round(cal.reference.start_rate_window_s / T)), predict=int(sc.predict_bus_delay),
        without_flare=int(cal.reference.start_rate_without_flare), handover_engine=int(sh.handover_uses_engine_torque),
        osc_reversals=sc.oscillation_reversals if integral else 0,
        predict_age=int(sc.predict_sample_age), age_max=sc.predict_sample_age_max_s,
        **schedule_constants(schedule or default_schedule(), T),
    )


def constants_records(consts: list[dict]) -> np.ndarray:
    """The constants records (CONST_DTYPE) of variants given as ``constants`` dicts."""
    c = np.zeros(len(consts), CONST_DTYPE)
    for i, d in enumerate(consts):
        for name in CONST_DTYPE.names:
            c[name][i] = d[name]
    return c


def _tables(cal: Calibration, schedule: ShiftSchedule) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    tc = cal.torque_converter
    return [(cal.clutch_b.mu_slip_rad_s, cal.clutch_b.mu), (tc.speed_ratio, tc.k_factor_rad_s_per_sqrt_nm),
            (tc.torque_ratio_sr, tc.torque_ratio), (cal.shift.upshift_throttle_pct, cal.shift.upshift_speed_kmh),
            (schedule.downshift_pedal_pct, schedule.downshift_speed_kmh)]


def table_rows(cal: Calibration, schedule: ShiftSchedule, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One variant's lookup tables as the compiled logic reads them: breakpoints and values
    (N_TABLES, ``length``; zeros past each table's end) and the tables' lengths."""
    tx, ty, tn = np.zeros((N_TABLES, length)), np.zeros((N_TABLES, length)), np.zeros(N_TABLES, np.int64)
    for j, (x, y) in enumerate(_tables(cal, schedule)):
        if len(x) > length:
            raise ValueError(f"tcu: table {j} has {len(x)} breakpoints, the logic's arrays hold {length}")
        tx[j, :len(x)], ty[j, :len(y)], tn[j] = x, y, len(x)
    return tx, ty, tn
