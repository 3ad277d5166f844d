"""Shift phases and controller kinds; the integer values are the DBC value table."""
from __future__ import annotations

from enum import IntEnum


class ShiftPhase(IntEnum):
    IDLE = 0  # in gear, no shift in progress
    FILL = 1  # clutch B fast fill + hold at the kiss point
    TORQUE = 2  # torque hand-over from brake A to clutch B
    INERTIA = 3  # closed-loop slip control (the paper's controller)
    LOCKUP = 4  # clutch B locked, ramp to full pressure
    ABORT_RAMP = 5  # sensor fault during the inertia phase: finish engagement open loop
    FAULT = 6  # sensor fault outside a shift: hold gear, inhibit shifts
    ABORT_RETURN = 7  # sensor fault before the inertia phase: return to 1st


class ShiftType(IntEnum):
    """The shift running (TCU_Status.ShiftType)."""
    NONE = 0
    POWER_ON_UP = 1  # 1->2 under power: the paper's inertia-phase controller
    POWER_OFF_UP = 2  # 1->2 with the foot off the pedal (lift-foot)
    COAST_DOWN = 3  # 2->1 coasting or braking, near standstill
    POWER_ON_DOWN = 4  # 2->1 under power (kickdown, or the downshift line with the pedal pressed)


class ShiftReason(IntEnum):
    """Why the shift runs, or between shifts why one the schedule asks for is held
    (TCU_Status.ShiftReason)."""
    NONE = 0
    UP_LINE = 1
    DOWN_LINE = 2
    KICKDOWN = 3
    HELD_MIN_TIME = 4  # the minimum time in gear has not passed
    HELD_HUNTING = 5  # the opposite shift came too recently, with a steady pedal
    HELD_SELECTOR = 6  # selector in N, P or R: no upshift
    HELD_FAULT = 7  # the driver's demand is invalid or missing (or the speeds are)
    HELD_LIFT_FOOT = 8  # an upshift waits while the pedal falls fast: typed where it settles


class ControllerKind(IntEnum):
    SF = 0  # state feedback on the true pressure (emulator only: needs PLANT_Truth)
    OFB = 1  # observer-based output feedback, no integral
    OFB_INT = 2  # observer-based output feedback with integral action

    @classmethod
    def parse(cls, text: str) -> "ControllerKind":
        key = text.strip().lower().replace("-", "_")
        for k in cls:
            if k.name.lower() == key:
                return k
        raise ValueError(f"controller {text!r}: expected one of sf, ofb, ofb-int")

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")


# The controllers' names on every command line, in the paper's order.
CONTROLLERS: tuple[str, ...] = tuple(k.label for k in ControllerKind)
