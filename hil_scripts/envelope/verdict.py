"""When an envelope case passes: the shift completes, its inertia phase lasts within a window,
the max slip tracking error and the lock-up jerk stay within their limits. The power-on
upshift's (the defaults here): 0.40 +- 0.05 s, 15 rad/s, 60 m/s^3; the other shift types have
their own (hil_scripts.envelope.shift_types)."""
from __future__ import annotations

from dataclasses import dataclass

INERTIA_WINDOW_S = (0.35, 0.45)
MAX_ERROR_LIMIT_RAD_S = 15.0
# A jerk a driver still calls smooth for a 1-2 upshift at full load; the shipped
# scenarios land at 15-45 m/s^3 with the filter of metrics.py.
LOCKUP_JERK_LIMIT_M_S3 = 60.0


@dataclass(frozen=True)
class Criteria:
    inertia_window_s: tuple = INERTIA_WINDOW_S
    max_error_rad_s: float = MAX_ERROR_LIMIT_RAD_S
    lockup_jerk_m_s3: float = LOCKUP_JERK_LIMIT_M_S3

    def limits(self) -> dict:
        """As the sweep's report gives them."""
        return {"inertia_phase_s": self.inertia_window_s, "max_abs_slip_error_rad_s": self.max_error_rad_s,
                "lockup_jerk_max_m_s3": self.lockup_jerk_m_s3}


REASONS = ("shift not completed", "inertia phase", "max slip error", "lock-up jerk")


def reason_class(why: str) -> str:
    """Which of REASONS a verdict's line is."""
    return next((r for r in REASONS if why.startswith(r)), why)


def verdict(summary: dict, criteria: Criteria = Criteria()) -> list[str]:
    """Reasons a case fails (empty: it passes)."""
    why = []
    if not summary.get("shift_completed"):
        return ["shift not completed"]
    lo, hi = criteria.inertia_window_s
    d = summary.get("inertia_phase_s")
    if d is None or not lo <= d <= hi:
        why.append(f"inertia phase {d} s outside {tuple(criteria.inertia_window_s)}")
    e = summary.get("max_abs_slip_error_rad_s")
    if e is None or e > criteria.max_error_rad_s:
        why.append(f"max slip error {e} > {criteria.max_error_rad_s} rad/s")
    j = summary.get("lockup_jerk_max_m_s3")
    if j is None or j > criteria.lockup_jerk_m_s3:
        why.append(f"lock-up jerk {j} > {criteria.lockup_jerk_m_s3} m/s^3")
    return why
