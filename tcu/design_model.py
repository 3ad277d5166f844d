"""The controller's design model (paper eqs. 1-2, 4, 7), built from the calibration.

Driveline in the inertia phase of the 1->2 upshift, brake A released, shaft rigid, no tire
slip. With q = (w_t, w_out) the Lagrange mass matrix is
    M = [[J_in + g^2 I_r, -g(1+g) I_r], [-g(1+g) I_r, J_out + (1+g)^2 I_r]]
and the generalized forces [T_t - T_B, T_B - T_ve]. The paper's C_ij are the entries of
M^-1 that multiply T_t (C_11, C_21), the clutch torque T_B (C_13, C_23) and the load T_ve
(C_14, C_24):
    dw_t/dt   = C11 T_t + C13 T_B + C14 T_ve
    dw_out/dt = C21 T_t + C23 T_B + C24 T_ve
and the clutch-B slip x = w_t - w_out follows with (C1j - C2j).

Pressure is in kPa throughout (the paper's x_2 = p/1000), so a_1 and G carry the *1000.

The constants feed the compiled logic (tcu.core); the methods here evaluate the model in
numpy, for the gain checks (tcu.gain_conditions) and the tests' design-model plant.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibration import Calibration
from .tables import Table1D


@dataclass(frozen=True)
class DesignModel:
    c11: float
    c13: float
    c14: float
    c21: float
    c23: float
    c24: float
    rna_b_m3: float  # R*N*A of clutch B: torque per (mu * Pa)
    rn_fs_b_nm: float  # R*N*F_s of clutch B: spring torque per mu
    a22_per_s: float  # -1/tau_cv
    b2_kpa_per_a_s: float  # K_cv/tau_cv
    mu: Table1D
    mu_min: float
    k_factor: Table1D
    torque_ratio: Table1D
    final_drive_ratio: float
    wheel_radius_m: float
    road_force_const_n: float  # rolling resistance (grade 0 nominal)
    road_force_quad_n_per_m2_s2: float  # 0.5 rho CdA

    @classmethod
    def from_calibration(cls, cal: Calibration) -> "DesignModel":
        d = cal.design_model
        g = d.gamma
        j_out = d.carrier_inertia_kg_m2 + (d.vehicle_mass_kg * d.wheel_radius_m**2 + d.wheel_inertia_kg_m2) / d.final_drive_ratio**2
        m = np.array([
            [d.input_inertia_kg_m2 + g * g * d.ring_inertia_kg_m2, -g * (1 + g) * d.ring_inertia_kg_m2],
            [-g * (1 + g) * d.ring_inertia_kg_m2, j_out + (1 + g) ** 2 * d.ring_inertia_kg_m2],
        ])
        mi = np.linalg.inv(m)
        cb = cal.clutch_b
        tc = cal.torque_converter
        return cls(
            c11=float(mi[0, 0]), c13=float(mi[0, 1] - mi[0, 0]), c14=float(-mi[0, 1]),
            c21=float(mi[1, 0]), c23=float(mi[1, 1] - mi[1, 0]), c24=float(-mi[1, 1]),
            rna_b_m3=cb.radius_m * cb.surfaces * cb.piston_area_m2,
            rn_fs_b_nm=cb.radius_m * cb.surfaces * cb.spring_force_n,
            a22_per_s=-1.0 / cal.valve.tau_cv_s,
            b2_kpa_per_a_s=cal.valve.gain_kpa_per_a / cal.valve.tau_cv_s,
            mu=cb.mu_table,
            mu_min=cal.slip_controller.mu_min,
            k_factor=Table1D(tc.speed_ratio, tc.k_factor_rad_s_per_sqrt_nm, "k_factor"),
            torque_ratio=Table1D(tc.torque_ratio_sr, tc.torque_ratio, "torque_ratio"),
            final_drive_ratio=d.final_drive_ratio,
            wheel_radius_m=d.wheel_radius_m,
            road_force_const_n=d.rolling_resistance * d.vehicle_mass_kg * d.gravity_m_s2,
            road_force_quad_n_per_m2_s2=0.5 * d.air_density_kg_m3 * d.drag_area_m2,
        )

    # --- lookup-table terms -------------------------------------------------------------
    def mu_of_slip(self, slip_rad_s):
        return np.maximum(self.mu(np.abs(slip_rad_s)), self.mu_min)

    def turbine_torque_nm(self, engine_speed_rad_s, turbine_speed_rad_s):
        """T_t from the converter's K-factor and torque-ratio tables (pump torque (w_e/K)^2)."""
        we = np.maximum(engine_speed_rad_s, 1.0)
        sr = np.clip(turbine_speed_rad_s / we, 0.0, 1.0)
        k = self.k_factor(sr)
        return self.torque_ratio(sr) * (we / k) ** 2

    def load_torque_nm(self, output_speed_rad_s):
        """T_ve: nominal road load (flat road) at the transmission output."""
        v = output_speed_rad_s / self.final_drive_ratio * self.wheel_radius_m
        force = self.road_force_const_n + self.road_force_quad_n_per_m2_s2 * v * v
        return force * self.wheel_radius_m / self.final_drive_ratio

    # --- paper eqs. (2), (4) ----------------------------------------------------------
    @property
    def a1(self) -> float:
        """(C13 - C23) R N A * 1000: slip acceleration per (mu * kPa)."""
        return (self.c13 - self.c23) * self.rna_b_m3 * 1000.0

    def f1_f2(self, slip_rad_s, mu, turbine_torque_nm, load_torque_nm):
        f1 = self.c11 * turbine_torque_nm + self.c14 * load_torque_nm - self.c13 * mu * self.rn_fs_b_nm
        f2 = ((self.c11 - self.c21) * turbine_torque_nm + (self.c14 - self.c24) * load_torque_nm
              - (self.c13 - self.c23) * mu * self.rn_fs_b_nm)
        return f1, f2

    def g1_g2(self, mu):
        """G(y) of eq. (4), per kPa."""
        return self.c13 * mu * self.rna_b_m3 * 1000.0, (self.c13 - self.c23) * mu * self.rna_b_m3 * 1000.0
