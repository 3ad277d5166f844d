"""The shift types a sweep can be about (`tcu-hil sweep --shift TYPE`): for each, the driver's
script that brings it in every case of the envelope, the run's length, and its pass criteria
(docs/sweeps.md, "Per shift type").

The power-on upshift is the scenario's own drive-away (its throttle profile), as every sweep
before this had it. The other three are driven by a two-stage script in the compiled closed
loop (hil_scripts.sim.closed_loop.MANOEUVRE_FIELDS): a first pedal, and once the vehicle is
fast enough (in the gear given, between shifts) a second pedal and a brake, each at its rate.
The triggers are speeds, not times, so that a heavy car on a slope gets its shift as a light
one on the level does."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from tcu.phases import ShiftType

from hil_scripts.envelope.verdict import LOCKUP_JERK_LIMIT_M_S3, Criteria
from hil_scripts.sim.closed_loop import MANOEUVRE_FIELDS, SimOptions


@dataclass(frozen=True)
class ShiftSweep:
    name: str
    shift_type: int  # TCU_Status.ShiftType (0: the first shift of the scenario's drive-away)
    manoeuvre: tuple  # MANOEUVRE_FIELDS; (): the scenario's throttle profile
    max_duration_s: float
    criteria: Criteria
    about: str


SHIFTS = {s.name: s for s in (
    # the paper's shift: the inertia phase 0.40 +- 0.05 s, 15 rad/s (as every sweep so far)
    ShiftSweep("power_on_up", 0, (), 9.0, Criteria(),
               "the scenario's drive-away"),
    # 60 % until 22 km/h, then off the pedal at 300 %/s: the lift-foot upshift, 0.6 s reference
    ShiftSweep("power_off_up", int(ShiftType.POWER_OFF_UP), (60.0, 22.0, 0.0, 0.0, 0.0, 300.0, 0.0, 150.0), 9.0,
               Criteria((0.45, 0.65), 10.0, LOCKUP_JERK_LIMIT_M_S3),
               "60 % pedal to 22 km/h, then off the pedal at 300 %/s"),
    # 35 % to 22 km/h in 2nd (a heavy car on an 8 deg slope gets there), then off the pedal and
    # 15 bar of brake: the coast downshift at the down line of a closed pedal (8 km/h)
    ShiftSweep("coast_down", int(ShiftType.COAST_DOWN), (35.0, 22.0, 2.0, 0.0, 0.0, 300.0, 15.0, 50.0), 14.0,
               Criteria((0.25, 0.45), 10.0, LOCKUP_JERK_LIMIT_M_S3),
               "35 % pedal to 22 km/h in 2nd, then off the pedal and 15 bar of brake to a stop"),
    # 15 % pedal, and 0.9 s after 2nd is reached (the schedule's minimum time in gear, 1 s from
    # the gear change) floored at 300 %/s: the kickdown, at 20-26 km/h in the shipped scenarios.
    # A speed trigger (24 km/h) lost 17 % of the cases: uphill a heavy car never got there,
    # downhill a light one was past the kickdown's 35 km/h by the end of its dwell
    ShiftSweep("power_on_down", int(ShiftType.POWER_ON_DOWN), (15.0, 0.0, 2.0, 0.9, 100.0, 300.0, 0.0, 150.0),
               14.0, Criteria((0.25, 0.45), 10.0, LOCKUP_JERK_LIMIT_M_S3),
               "15 % pedal, then floored at 300 %/s 0.9 s after the upshift to 2nd (a kickdown)"),
)}
assert all(not s.manoeuvre or len(s.manoeuvre) == len(MANOEUVRE_FIELDS) for s in SHIFTS.values())


def parse_shift(text: str) -> ShiftSweep:
    key = text.strip().lower().replace("-", "_")
    if key not in SHIFTS:
        raise ValueError(f"--shift {text!r}: expected one of {', '.join(SHIFTS)}")
    return SHIFTS[key]


def options_for(shift: ShiftSweep, base: SimOptions) -> SimOptions:
    """The sweep's options with this shift's script, type and run length."""
    return dataclasses.replace(base, shift_type=shift.shift_type, manoeuvre=shift.manoeuvre,
                               max_duration_s=max(base.max_duration_s, shift.max_duration_s))
