"""The controller's own design model (paper eq. 1) as a plant, integrated finely.

Used by tests to check the observer and the control law where the model is exact: no
engine dynamics, no shaft, no tire, valve = first-order lag with the nominal gain.
"""
from __future__ import annotations

from dataclasses import dataclass

from tcu.design_model import DesignModel


@dataclass
class DesignState:
    turbine_speed_rad_s: float
    output_speed_rad_s: float
    pressure_kpa: float

    @property
    def slip(self) -> float:
        return self.turbine_speed_rad_s - self.output_speed_rad_s


class DesignPlant:
    """x1' = C13 mu RNA p + f1, x2' = (C13-C23) mu RNA p + f2, p' = (K u - p)/tau."""

    def __init__(self, model: DesignModel, engine_speed_rad_s: float, state: DesignState, gain_kpa_per_a: float, tau_s: float):
        self.m = model
        self.we = engine_speed_rad_s
        self.s = state
        self.k = gain_kpa_per_a
        self.tau = tau_s

    def derivs(self, s: DesignState, u: float):
        m = self.m
        mu = m.mu_of_slip(s.slip)
        tt = m.turbine_torque_nm(self.we, s.turbine_speed_rad_s)
        tl = m.load_torque_nm(s.output_speed_rad_s)
        f1, f2 = m.f1_f2(s.slip, mu, tt, tl)
        g1, g2 = m.g1_g2(mu)
        dwt = g1 * s.pressure_kpa + f1
        dslip = g2 * s.pressure_kpa + f2
        dp = (self.k * u - s.pressure_kpa) / self.tau
        return dwt, dwt - dslip, dp

    def step(self, u: float, dt: float, substeps: int = 20):
        h = dt / substeps
        for _ in range(substeps):  # RK4
            s0 = self.s
            k1 = self.derivs(s0, u)
            s1 = DesignState(*(a + 0.5 * h * b for a, b in zip(_vec(s0), k1)))
            k2 = self.derivs(s1, u)
            s2 = DesignState(*(a + 0.5 * h * b for a, b in zip(_vec(s0), k2)))
            k3 = self.derivs(s2, u)
            s3 = DesignState(*(a + h * b for a, b in zip(_vec(s0), k3)))
            k4 = self.derivs(s3, u)
            self.s = DesignState(*(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                                   for a, b1, b2, b3, b4 in zip(_vec(s0), k1, k2, k3, k4)))
        return self.s


def _vec(s: DesignState):
    return (s.turbine_speed_rad_s, s.output_speed_rad_s, s.pressure_kpa)
