"""RoutineControl 0x0301 "neutral idle check": a stationary test of the turbine-speed path.

In 1st gear at idle (standstill or creeping) the turbine turns with the output. The routine releases brake A (and
keeps clutch B empty), so the gearbox is in neutral and the converter spins the turbine up
toward the engine's idle speed. It passes when the turbine reaches ``ratio`` x engine speed
within ``max_s`` (sensor, converter and brake release all working), fails when it does not,
and aborts when the conditions go (throttle pressed, speeds invalid, a shift requested).
Brake A is re-applied when it ends, whatever the outcome. It runs over some hundreds of
ticks; the TCU answers 0x78 (response pending) at the start and the result at the end.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = ["NeutralIdleCheck", "ROUTINE_ID", "RESULT_NAMES"]

ROUTINE_ID = 0x0301
RUNNING, PASSED, FAILED, ABORTED, STOPPED = 0, 1, 2, 3, 4
RESULT_NAMES = ("running", "passed", "failed", "aborted", "stopped")


@dataclass(frozen=True)
class RoutineConditions:
    # |output speed| below this: standstill or creeping (the plant has no park pawl and no
    # brake pedal, so at idle in 1st the vehicle creeps at ~8 rad/s output, ~2 km/h)
    creep_max_rad_s: float = 15.0
    throttle_max_pct: float = 2.0
    ratio: float = 0.7  # turbine / engine speed that passes
    engine_min_rad_s: float = 30.0  # an engine that runs
    max_s: float = 1.0


class NeutralIdleCheck:
    def __init__(self, cond: RoutineConditions = RoutineConditions()) -> None:
        self.cond = cond
        self.status: int | None = None  # None: never run
        self.t0 = 0.0
        self.turbine = self.engine = 0.0
        self.time_to_pass_s: float | None = None

    @property
    def running(self) -> bool:
        return self.status == RUNNING

    def conditions_ok(self, live) -> bool:
        c = self.cond
        return (live.phase_idle and live.current_gear == 1 and abs(live.output_speed) < c.creep_max_rad_s
                and live.throttle < c.throttle_max_pct and live.speeds_valid)

    def start(self, now_s: float) -> None:
        self.status, self.t0, self.time_to_pass_s = RUNNING, now_s, None
        self.turbine = self.engine = 0.0

    def stop(self) -> None:
        if self.running:
            self.status = STOPPED

    def step(self, now_s: float, live) -> bool:
        """One tick while running; True when it has just ended."""
        c = self.cond
        self.turbine, self.engine = live.turbine_speed, live.engine_speed
        if not (live.phase_idle and live.throttle < c.throttle_max_pct and live.speeds_valid):
            self.status = ABORTED
        elif self.engine > c.engine_min_rad_s and self.turbine >= c.ratio * self.engine:
            self.status, self.time_to_pass_s = PASSED, now_s - self.t0
        elif now_s - self.t0 > c.max_s:
            self.status = FAILED
        return self.status != RUNNING

    def valve_override(self) -> tuple[float, float] | None:
        """(valve A, valve B) currents while running: both released."""
        return (0.0, 0.0) if self.status == RUNNING else None

    def result(self) -> bytes:
        """status, turbine and engine speed at the end (0.1 rad/s), time to pass (ms, 0xFFFF: none)."""
        t = 0xFFFF if self.time_to_pass_s is None else min(int(round(self.time_to_pass_s * 1000)), 0xFFFE)
        clamp = lambda v: max(-32768, min(32767, int(round(v * 10))))  # noqa: E731
        return struct.pack(">BhhH", self.status or 0, clamp(self.turbine), clamp(self.engine), t)
