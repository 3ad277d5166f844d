"""The plant's compiled model's data layout: the constants and state records' fields, the
output and energy columns, the table slots, and ``derive``, which turns PlantParams into a
variant's constants (plain Python). plant_emulator.core builds the arrays from these and
runs the model on them; the names here are re-exported there.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .params import PlantParams

RPM = math.pi / 30.0
SELECTOR_P, SELECTOR_R, SELECTOR_N, SELECTOR_D = 0.0, 1.0, 2.0, 3.0  # DRIVER_Demand.Selector's values
NOMINAL_DT_S = 1e-3

# lookup tables, one slot each
T_FULL, T_K, T_TR, T_MUA, T_MUB = range(5)
_TABLES = ("tab_full", "tab_k", "tab_tr", "tab_muA", "tab_muB")

_CONST_FIELDS = (
    "Je", "f0", "f1", "f2", "xc_per_w", "w_idle", "kp", "ki", "gmax", "w_cut", "inv_lim_band",
    "cap", "sr_c", "cf_c", "cf_slope", "kover", "w_min",
    "g", "g1", "g1_g", "m11", "m12", "m22", "i11", "i12", "i22", "uA1", "uA2", "uB1", "uB2",
    "Gaa", "Gab", "Gbb", "idet", "uA2_G", "uB2_G", "inv_fd",
    "rnA", "areaA", "fsA", "musA", "pkA", "ppreA", "dpkA", "invRA", "KcA", "gainA", "imaxA", "plineA",
    "alphaA", "tauA",
    "rnB", "areaB", "fsB", "musB", "pkB", "ppreB", "dpkB", "invRB", "KcB", "gainB", "imaxB", "plineB",
    "alphaB", "tauB",
    "ks", "cs", "B", "C", "E", "DFz", "inv_sigma", "clow", "inv_vlow", "m", "inv_m", "r", "Jw",
    "froll0", "fgrade", "hrcda", "inv_vreg", "t_launch", "inv_ramp", "thr_pct", "h_nom",
    # a grade set while running (set_inputs): m g, and the tyre's load and rolling force per cos(grade)
    "mg", "dfz_cos", "froll_cos", "brk_nm_per_bar",
)
CONST_DTYPE = np.dtype([(n, np.float64) for n in _CONST_FIELDS] + [("substeps", np.int64)])

_STATE_FIELDS = (
    # integrated
    "t", "we", "wt", "wc", "ww", "v", "th", "kap", "x", "pvA", "sA", "pvB", "sB", "gov",
    "lockA", "lockB", "dirA", "dirB",
    "E_engine_work", "E_tc_loss", "E_a_loss", "E_b_loss", "E_damp_loss", "E_tire_loss", "E_road_work", "E_pe",
    "E_brk_loss",
    # inputs from outside (set_inputs): the driver's pedal (%, < 0: the scenario's throttle
    # profile), brake pressure (bar), selector (DBC value), and the road forces of the grade
    "pedal", "brake_bar", "selector", "fgrade_v", "froll_v", "dfz_v",
    # evaluated at the current state
    "thr", "gov_err", "te", "sr", "timp", "tt", "dws", "ts", "tload", "pA", "pB", "wr", "slB",
    "capAs", "capBs", "TA2", "TB2", "TA1", "TB1", "TA", "TB", "qd1", "qd2", "ae", "fx", "vs", "froad",
    "aw", "av", "tbrk",
)
STATE_DTYPE = np.dtype([(n, np.float64) for n in _STATE_FIELDS])

# PlantOutputs' fields in order (plant_emulator.plant), and the energy ledger's
OUTPUT_FIELDS = ("t_s", "throttle_pct", "engine_speed_rad_s", "engine_torque_nm", "turbine_speed_rad_s",
                 "turbine_torque_nm", "output_speed_rad_s", "clutch_b_slip_rad_s", "ring_speed_rad_s",
                 "pressure_a_kpa", "pressure_b_kpa", "brake_a_torque_nm", "clutch_b_torque_nm", "brake_a_locked",
                 "clutch_b_locked", "output_torque_nm", "shaft_torque_nm", "wheel_speed_rad_s", "vehicle_speed_m_s",
                 "vehicle_accel_m_s2", "clutch_b_power_w", "valves_deenergized",
                 # the driver's demand (DRIVER_Demand; selector as the DBC's value: 3 = D)
                 "pedal_pct", "brake_pressure_bar", "selector")
ENERGY_FIELDS = ("engine_work_j", "tc_loss_j", "brake_a_loss_j", "clutch_b_loss_j", "shaft_damping_loss_j",
                 "tire_slip_loss_j", "service_brake_loss_j", "road_load_work_j", "potential_energy_j", "kinetic_energy_j")
# column index of each output by name, a constant the compiled code can read (Y.t_s == 0)
Y = NamedTuple("OutputIndex", [(name, int) for name in OUTPUT_FIELDS])(*range(len(OUTPUT_FIELDS)))
N_OUT = len(OUTPUT_FIELDS)


class PlantArrays(NamedTuple):
    """N plant variants: constants, state, tables (x, y, slope, length) and delay lines."""
    k: np.ndarray       # (N,) CONST_DTYPE
    s: np.ndarray       # (N,) STATE_DTYPE
    tx: np.ndarray      # (N, 5, L) breakpoints
    ty: np.ndarray      # (N, 5, L) values
    tsl: np.ndarray     # (N, 5, L) slopes
    tn: np.ndarray      # (N, 5) int64 lengths
    dbuf: np.ndarray    # (N, 2, D) valve A / B delay lines (pressure commands, Pa)
    dpos: np.ndarray    # (N, 2) int64 write position
    dlen: np.ndarray    # (N, 2) int64 delay in sub-steps

    def take(self, rows) -> "PlantArrays":
        """The variants at ``rows`` (copies), e.g. to fork a simulation."""
        return PlantArrays(*(a[rows] for a in self))


# --- building the arrays from parameters (Python) ------------------------------------------
def derive(p: PlantParams, h: float) -> dict:
    """Flat dict of derived constants (floats) and tables ((xp, fp) pairs, key 'tab_*')."""
    e, tc, dl = p.engine, p.torque_converter, p.driveline
    d: dict = {}
    # engine
    d["Je"] = e.inertia_kg_m2
    d["tab_full"] = (tuple(v * RPM for v in e.full_load_speed_rpm),
                     tuple(v * e.torque_scale for v in e.full_load_torque_nm))
    d["f0"], d["f1"], d["f2"] = (e.friction_c0_nm, e.friction_c1_nm_s_per_rad,
                                 e.friction_c2_nm_s2_per_rad2)
    d["xc_per_w"] = e.part_load_shape / (e.part_load_ref_rpm * RPM)
    d["w_idle"] = e.idle_speed_rpm * RPM
    d["kp"], d["ki"], d["gmax"] = (e.idle_gov_kp_nm_s_per_rad, e.idle_gov_ki_nm_per_rad,
                                   e.idle_gov_max_torque_nm)
    d["w_cut"] = e.fuel_cut_rpm * RPM
    d["inv_lim_band"] = 1.0 / ((e.fuel_cut_rpm - e.limiter_start_rpm) * RPM)
    # torque converter
    d["cap"] = tc.capacity_scale
    d["tab_k"] = (tc.k_factor_sr, tc.k_factor_rad_s_per_sqrt_nm)
    d["tab_tr"] = (tc.torque_ratio_sr, tc.torque_ratio)
    d["sr_c"] = tc.k_factor_sr[-1]
    d["cf_c"] = 1.0 / tc.k_factor_rad_s_per_sqrt_nm[-1] ** 2
    d["cf_slope"] = d["cf_c"] / (1.0 - d["sr_c"])
    d["kover"] = tc.overrun_capacity_ratio
    d["w_min"] = tc.min_speed_rad_s
    # planetary
    g = dl.gamma
    J_in = dl.turbine_inertia_kg_m2 + dl.sun_other_inertia_kg_m2
    Ir = dl.ring_inertia_kg_m2
    J_out = dl.carrier_inertia_kg_m2
    m11 = J_in + g * g * Ir
    m12 = -g * (1 + g) * Ir
    m22 = J_out + (1 + g) ** 2 * Ir
    det = m11 * m22 - m12 * m12
    i11, i12, i22 = m22 / det, -m12 / det, m11 / det
    d["g"], d["g1"], d["g1_g"] = g, 1 + g, (1 + g) / g
    d["m11"], d["m12"], d["m22"] = m11, m12, m22
    d["i11"], d["i12"], d["i22"] = i11, i12, i22
    aA, aB = (-g, 1 + g), (1.0, -1.0)
    uA = (i11 * aA[0] + i12 * aA[1], i12 * aA[0] + i22 * aA[1])
    uB = (i11 * aB[0] + i12 * aB[1], i12 * aB[0] + i22 * aB[1])
    Gaa = aA[0] * uA[0] + aA[1] * uA[1]
    Gab = aA[0] * uB[0] + aA[1] * uB[1]
    Gbb = aB[0] * uB[0] + aB[1] * uB[1]
    d["uA1"], d["uA2"], d["uB1"], d["uB2"] = uA[0], uA[1], uB[0], uB[1]
    d["Gaa"], d["Gab"], d["Gbb"] = Gaa, Gab, Gbb
    d["idet"] = 1.0 / (Gaa * Gbb - Gab * Gab)
    d["uA2_G"], d["uB2_G"] = uA[1] / Gaa, uB[1] / Gbb
    d["inv_fd"] = 1.0 / dl.final_drive_ratio
    # friction elements and valves
    for tag, el, va in (("A", p.brake_a, p.valve_a), ("B", p.clutch_b, p.valve_b)):
        fs = el.spring_force_n * el.spring_force_scale
        pk = fs / el.piston_area_m2
        d["rn" + tag] = el.radius_m * el.friction_surfaces * el.mu_scale
        d["area" + tag] = el.piston_area_m2
        d["fs" + tag] = fs
        d["tab_mu" + tag] = (el.mu_slip_rad_s, el.mu)
        d["mus" + tag] = el.mu_static
        d["pk" + tag] = pk
        d["ppre" + tag] = pk * el.spring_preload_fraction
        d["dpk" + tag] = pk * (1.0 - el.spring_preload_fraction)
        rfill = 1e6 * el.fill_time_s_at_1mpa            # Pa.s per unit stroke
        d["invR" + tag] = 1.0 / rfill
        d["Kc" + tag] = rfill / el.chamber_tau_s        # Pa per unit s beyond kiss
        d["gain" + tag] = va.gain_kpa_per_a * 1e3 * va.gain_scale
        d["imax" + tag] = va.max_current_a
        d["pline" + tag] = va.line_pressure_kpa * 1e3
        d["alpha" + tag] = 1.0 - math.exp(-h / va.tau_s)
        d["tau" + tag] = va.tau_s
        d["delay" + tag] = int(round(va.dead_time_s / h))
    # shaft, tyre, vehicle, road
    d["ks"], d["cs"] = p.shaft.stiffness_nm_per_rad, p.shaft.damping_nm_s_per_rad
    t, v, r = p.tire, p.vehicle, p.road
    grade = math.radians(r.grade_deg)
    mg = v.mass_kg * r.gravity_m_s2
    d["B"], d["C"], d["E"] = t.magic_b, t.magic_c, t.magic_e
    d["DFz"] = t.magic_d * t.normal_load_fraction * mg * math.cos(grade)
    d["inv_sigma"] = 1.0 / t.relaxation_length_m
    d["clow"] = t.low_speed_damping_n_s_per_m
    d["inv_vlow"] = 1.0 / t.low_speed_threshold_m_s
    d["m"], d["inv_m"] = v.mass_kg, 1.0 / v.mass_kg
    d["r"], d["Jw"] = v.wheel_radius_m, v.wheel_inertia_kg_m2
    d["froll0"] = r.rolling_coeff * mg * math.cos(grade)
    d["fgrade"] = mg * math.sin(grade)
    d["hrcda"] = 0.5 * r.air_density_kg_m3 * r.cd_a_m2
    d["mg"] = mg
    d["dfz_cos"] = t.magic_d * t.normal_load_fraction * mg
    d["froll_cos"] = r.rolling_coeff * mg
    d["brk_nm_per_bar"] = v.service_brake_nm_per_bar
    d["inv_vreg"] = 1.0 / r.rolling_reg_speed_m_s
    # driver
    dr = p.driver
    d["t_launch"] = dr.launch_delay_s
    d["inv_ramp"] = 1.0 / max(dr.throttle_ramp_s, 1e-9)
    d["thr_pct"] = dr.throttle_pct
    d["h_nom"] = h
    d["substeps"] = p.integration.substeps
    return d
