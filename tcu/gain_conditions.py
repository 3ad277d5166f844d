"""The paper's stated gain conditions, checked numerically for a calibration.

Section 3.3 asks for kappa_i > 0 (i = 1..5), kappa1 - kappa3 > 0, kappa2 - kappa4 - kappa5 > 0,
and then fixes kappa5 = kappa2 - kappa1 "to minimize the controller gain". With the
paper's kappa1 = 82, kappa2 = 15 that gives kappa5 = -67 < 0: the choice contradicts its
own assumption, and the offset bound (a2 + k2)^2 / (4 k1 (k2 - k1)) comes out negative,
i.e. it bounds nothing. The observer condition A22 - L G(y) < 0 does hold over the whole
mu table. The closed loop is still stable (the Lyapunov derivative -k1 e1^2 - k2 e2^2
needs only k1, k2 > 0); only the paper's ISS bookkeeping for the observer error fails.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibration import Calibration
from .design_model import DesignModel


@dataclass(frozen=True)
class Condition:
    name: str
    value: float
    holds: bool
    note: str = ""


def check_gain_conditions(cal: Calibration) -> list[Condition]:
    m = DesignModel.from_calibration(cal)
    k1, k2 = cal.slip_controller.kappa1_per_s, cal.slip_controller.kappa2_per_s
    a2 = m.a22_per_s
    k5 = k2 - k1  # the paper's choice after eq. (21)
    bound_den = 4.0 * k1 * (k2 - k1)
    mus = np.linspace(min(cal.clutch_b.mu), max(cal.clutch_b.mu), 50)
    g1, g2 = m.g1_g2(mus)
    poles = m.a22_per_s - (cal.observer.l1 * g1 + cal.observer.l2 * g2)
    return [
        Condition("kappa1 > 0", k1, k1 > 0),
        Condition("kappa2 > 0", k2, k2 > 0),
        Condition("kappa5 = kappa2 - kappa1 > 0", k5, k5 > 0, "paper's choice after eq. (21)"),
        Condition("kappa2 - kappa5 > 0 (= kappa1)", k2 - k5, k2 - k5 > 0),
        Condition("offset bound (a2+k2)^2/(4 k1 (k2-k1)) >= 0", (a2 + k2) ** 2 / bound_den if bound_den else float("inf"),
                  bound_den > 0, "eq. (25) limit"),
        Condition("observer pole A22 - L G(y) < 0 (max over mu table)", float(np.max(poles)), bool(np.all(poles < 0)),
                  f"pole range {np.min(poles):.4g} .. {np.max(poles):.4g} 1/s"),
        Condition("|observer pole| * T (stiffness at the sample)", float(-np.min(poles) * cal.timing.sample_s),
                  True, "forward Euler needs < 2; we integrate exactly"),
    ]
