"""Open-loop, time-based valve-current script for a power-on 1->2 upshift (test helper and
a baseline for the closed-loop TCU).  Not a controller: no feedback at all.

Phases after ``t_shift_s``: fast fill of B, fill hold near the kiss point, torque phase
(B ramps up, A ramps down to zero), inertia phase (B held), then B to full current.
"""
from __future__ import annotations

from dataclasses import dataclass

from .plant import ValveCommand


@dataclass(frozen=True)
class UpshiftScript:
    t_shift_s: float = 2.6
    fast_fill_s: float = 0.045
    fast_fill_current_a: float = 1.0
    fill_hold_s: float = 0.10
    fill_hold_current_a: float = 0.07
    torque_phase_s: float = 0.12
    inertia_current_a: float = 0.36
    a_release_s: float = 0.10          # brake A ramps 1 -> 0 over this, from torque-phase start
    inertia_hold_s: float = 0.60       # B held at inertia_current_a, then ramp to full
    final_ramp_s: float = 0.10

    def command(self, t_s: float) -> ValveCommand:
        tau = t_s - self.t_shift_s
        if tau < 0.0:
            return ValveCommand(1.0, 0.0)
        t1 = self.fast_fill_s
        t2 = t1 + self.fill_hold_s
        t3 = t2 + self.torque_phase_s
        t4 = t3 + self.inertia_hold_s
        if tau < t1:
            ib = self.fast_fill_current_a
        elif tau < t2:
            ib = self.fill_hold_current_a
        elif tau < t3:
            ib = self.fill_hold_current_a + (self.inertia_current_a - self.fill_hold_current_a) * (tau - t2) / self.torque_phase_s
        elif tau < t4:
            ib = self.inertia_current_a
        else:
            ib = min(1.0, self.inertia_current_a + (1.0 - self.inertia_current_a) * (tau - t4) / self.final_ramp_s)
        ia = 1.0 if tau < t2 else max(0.0, 1.0 - (tau - t2) / self.a_release_s)
        return ValveCommand(ia, ib)

    @property
    def torque_phase_start_s(self) -> float:
        return self.t_shift_s + self.fast_fill_s + self.fill_hold_s

    @property
    def end_s(self) -> float:
        return (self.torque_phase_start_s + self.torque_phase_s + self.inertia_hold_s
                + self.final_ramp_s)


def run_open_loop(plant, script: UpshiftScript, t_end_s: float, dt_s: float = 1e-3,
                  every: int = 1):
    """Step ``plant`` (a Plant) with the script to t_end_s; return the list of outputs
    (every ``every``-th step)."""
    out = []
    n = int(round(t_end_s / dt_s))
    for k in range(n):
        o = plant.step(script.command(plant.t_s), dt_s)
        if (k + 1) % every == 0:
            out.append(o)
    return out
