"""The shift schedule: when the TCU asks for a gear, as calibration data and a compiled step.

Data: ``ShiftSchedule``, a frozen dataclass loaded once from TOML (``calibration/
shift_schedule.toml`` ships with the package), units in the names. It sits beside the
calibration, not in it: the calibration's fingerprint is what the validation run was recorded
against (docs/tuning/validation.md), and the schedule can change without moving it.

The upshift line is the calibration's own (``shift.upshift_throttle_pct`` /
``shift.upshift_speed_kmh``: the line the paper's single 1->2 upshift has always used, one
source of truth); the schedule adds the downshift line below it, at least
``hysteresis_min_kmh`` lower at every pedal (checked at load against the calibration it goes
with), and the guards real TCUs have:

- no new request while a shift runs (the request is that shift's target), except the driver's
  change of mind: a 2->1 whose kickdown is no longer latched, with 2nd above the up line at
  the pedal now (the pedal released), is called off (the request back to 2nd, reason up_line);
- a minimum time in a gear reached by a shift (``min_time_in_gear_s``; not after power-on nor
  after an aborted shift, which returns at once as before);
- no hunting: the opposite of the last shift is held for ``hunting_window_s`` after it ended
  while the pedal stays within ``hunting_pedal_band_pct`` of where it was when it started;
- kickdown: in 2nd between shifts, the pedal above ``kickdown_pedal_pct`` rising faster than
  ``kickdown_rate_pct_per_s`` latches a 2->1 request (below ``kickdown_speed_max_kmh``, the
  1st-gear overspeed limit) until the pedal falls ``kickdown_release_pct`` below that; it is
  not held as hunting (the driver asked for it);
- lift-foot: an upshift the up line asks for while the pedal falls faster than
  ``liftfoot_rate_pct_per_s`` waits until the pedal has settled (reason held_lift_foot), so
  that it is typed by where the pedal comes to rest: a driver who lifts off at 35 km/h in 1st
  gets the power-off upshift, not a power-on one started on the way down;
- no upshift with the selector in P, R or N; the driver's demand invalid or missing: no
  request at all (the gear is held, reason held_fault);
- the coast downshift before the stop: off the pedal (below ``power_on_pedal_min_pct``) the
  down line's speed rises by ``coast_downshift_lead_s`` times the deceleration (vehicle speed
  against its lag over ``decel_filter_s``), at most ``coast_downshift_margin_kmh`` below the
  up line, so that a braked car has 1st in before it stops.

The pedal's rate is the difference between the pedal and its first-order lag
(``pedal_rate_filter_s``) over that time constant: a ramp of r %/s reads r once the lag has
settled, a step reads its height over the time constant.

Step: ``decide`` (numba, inlined into tcu.core.step) over the core's constant and state
records, time passed in, no I/O. The request's reason and the shift type use the DBC's value
tables (tcu.phases.ShiftReason / ShiftType).
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from numba import njit

from .calibration import Calibration, CalibrationError
from .phases import ShiftReason
from .tables import Table1D

DEFAULT_SHIFT_SCHEDULE_PATH = Path(__file__).parent / "calibration" / "shift_schedule.toml"
SECTION = "shift_schedule"
SELECTOR_D = 3  # DRIVER_Demand.Selector's value of D

__all__ = ["ShiftSchedule", "load_shift_schedule", "schedule_constants", "decide", "DEFAULT_SHIFT_SCHEDULE_PATH"]


@dataclass(frozen=True)
class ShiftSchedule:
    # Downshift line 2->1: the vehicle speed below which 2->1 is asked for, over the pedal.
    downshift_pedal_pct: tuple[float, ...] = (0.0, 20.0, 50.0, 90.0, 100.0)
    downshift_speed_kmh: tuple[float, ...] = (8.0, 11.0, 18.0, 28.0, 30.0)
    hysteresis_min_kmh: float = 4.0  # the down line at least this far below the up line
    min_time_in_gear_s: float = 1.0
    hunting_window_s: float = 3.0
    hunting_pedal_band_pct: float = 10.0
    kickdown_pedal_pct: float = 85.0
    kickdown_rate_pct_per_s: float = 150.0
    kickdown_release_pct: float = 10.0
    kickdown_speed_max_kmh: float = 35.0
    pedal_rate_filter_s: float = 0.05
    power_on_pedal_min_pct: float = 5.0  # at or above: a power-on shift; below: power-off / coast
    # the 2->1 sequence (tcu/downshift.py): its pressure loop's gain against the upshift's kappa2
    downshift_gain_scale: float = 0.3
    # its release: the torque phase ends once B's modelled pressure is this close to the pressure
    # that carries the turbine torque; 1st gear's slip in its reference is low-passed over this
    downshift_release_band_kpa: float = 20.0
    downshift_sync_filter_s: float = 0.1
    liftfoot_rate_pct_per_s: float = 100.0  # an upshift waits while the pedal falls faster than this
    # the power-off upshift (docs/controller.md): clutch B's hold above its kiss point in the
    # fill, and the inertia phase's no-lurch reference's duration
    power_off_fill_margin_kpa: float = 20.0
    power_off_ref_duration_s: float = 0.6
    # after the fill time, B's hold rises at this rate until B bites (the slip this far below
    # its highest since the fast fill), at most until power_off_fill_max_s; at fill_s: no wait
    power_off_fill_ramp_kpa_per_s: float = 200.0
    power_off_bite_slip_rad_s: float = 30.0
    power_off_fill_max_s: float = 0.65
    # the coast downshift's point rises with the deceleration (the speed the shift loses), so
    # that 1st is in before the car stops: the down line plus this lead times the
    # deceleration, at most coast_downshift_margin_kmh below the up line (0: the down line)
    coast_downshift_lead_s: float = 0.35
    coast_downshift_margin_kmh: float = 1.0
    decel_filter_s: float = 0.1  # the deceleration: vehicle speed against its lag over this

    def line_speeds_kmh(self, cal: Calibration) -> list[tuple[float, float, float]]:
        """(pedal, up line, down line) at every breakpoint of either line."""
        sh = cal.shift
        up = Table1D(sh.upshift_throttle_pct, sh.upshift_speed_kmh, "shift.upshift_speed_kmh")
        down = Table1D(self.downshift_pedal_pct, self.downshift_speed_kmh, "downshift_speed_kmh")
        xs = sorted(set(sh.upshift_throttle_pct) | set(self.downshift_pedal_pct))
        return [(x, float(up(x)), float(down(x))) for x in xs]


# accepted ranges (a file outside them is an error naming the key)
BOUNDS = {"downshift_pedal_pct": (0.0, 100.0), "downshift_speed_kmh": (0.0, 300.0),
           "hysteresis_min_kmh": (0.0, 100.0), "min_time_in_gear_s": (0.0, 60.0), "hunting_window_s": (0.0, 60.0),
           "hunting_pedal_band_pct": (0.0, 100.0), "kickdown_pedal_pct": (0.0, 100.0),
           "kickdown_rate_pct_per_s": (1.0, 1e5), "kickdown_release_pct": (0.0, 100.0),
           "kickdown_speed_max_kmh": (0.0, 300.0), "pedal_rate_filter_s": (0.002, 5.0),
           "power_on_pedal_min_pct": (0.0, 100.0), "downshift_gain_scale": (0.05, 1.0),
           "liftfoot_rate_pct_per_s": (1.0, 1e5), "power_off_fill_margin_kpa": (0.0, 500.0),
           "downshift_release_band_kpa": (0.0, 1000.0), "downshift_sync_filter_s": (0.001, 1.0),
           "power_off_ref_duration_s": (0.05, 5.0), "power_off_fill_ramp_kpa_per_s": (0.0, 1e5),
           "power_off_bite_slip_rad_s": (0.0, 500.0), "power_off_fill_max_s": (0.0, 5.0),
           "coast_downshift_lead_s": (0.0, 5.0), "coast_downshift_margin_kmh": (0.0, 100.0),
           "decel_filter_s": (0.005, 5.0)}


def _err(source, msg) -> CalibrationError:
    return CalibrationError(f"shift schedule {source}: {msg}")


def load_shift_schedule(path: str | Path | None = None, calibration: Calibration | None = None) -> ShiftSchedule:
    """The schedule from ``path`` (default: the shipped one); keys not given keep the defaults.
    With ``calibration``, the down line is checked against its up line (the hysteresis)."""
    path = Path(path) if path is not None else DEFAULT_SHIFT_SCHEDULE_PATH
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise _err(path, f"cannot read: {exc.strerror if isinstance(exc, OSError) else exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise _err(path, f"not valid TOML: {exc}") from None
    extra = set(data) - {SECTION}
    if extra:
        raise _err(path, f"unknown section '{sorted(extra)[0]}', expected only [{SECTION}]")
    sec = data.get(SECTION, {})
    if not isinstance(sec, dict):
        raise _err(path, f"'{SECTION}' must be a table, got {sec!r}")
    defaults = {f.name: f.default for f in dataclasses.fields(ShiftSchedule)}
    kw = {}
    for key, val in sec.items():
        if key not in defaults:
            raise _err(path, f"unknown key '{SECTION}.{key}'")
        d = defaults[key]
        if isinstance(d, tuple):
            numbers = isinstance(val, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in val)
            if not numbers:
                raise _err(path, f"'{SECTION}.{key}' must be an array of numbers, got {val!r}")
            kw[key] = tuple(float(v) for v in val)
        else:
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                raise _err(path, f"'{SECTION}.{key}' must be a number, got {val!r}")
            kw[key] = float(val)
    sched = ShiftSchedule(**kw)
    check(sched, path, calibration)
    return sched


def check(sched: ShiftSchedule, source, calibration: Calibration | None = None) -> None:
    """Ranges, the down line as a table (equal lengths, increasing pedal), and with a
    calibration the hysteresis against its up line; raises CalibrationError naming the key."""
    for f in dataclasses.fields(sched):
        v, (lo, hi) = getattr(sched, f.name), BOUNDS[f.name]
        for x in (v if isinstance(v, tuple) else (v,)):
            if not (math.isfinite(x) and lo <= x <= hi):
                raise _err(source, f"'{SECTION}.{f.name}' must be in [{lo:g}, {hi:g}], got {x!r}")
    try:
        Table1D(sched.downshift_pedal_pct, sched.downshift_speed_kmh, f"{SECTION}.downshift_speed_kmh")
    except ValueError as exc:
        raise _err(source, str(exc)) from None
    if calibration is not None:
        for pedal, up, down in sched.line_speeds_kmh(calibration):
            if down > up - sched.hysteresis_min_kmh:
                raise _err(source, f"'{SECTION}.downshift_speed_kmh' must lie at least hysteresis_min_kmh "
                                   f"({sched.hysteresis_min_kmh:g}) below the upshift line "
                                   f"({up:g} km/h at {pedal:g} %), got {down:g} km/h")


def schedule_constants(sched: ShiftSchedule, sample_s: float) -> dict:
    """The schedule's scalars for the core's constants record (tcu.core.CONST_DTYPE)."""
    return dict(
        sc_min_gear_s=sched.min_time_in_gear_s, sc_hunt_s=sched.hunting_window_s,
        sc_hunt_band=sched.hunting_pedal_band_pct, sc_kick_pct=sched.kickdown_pedal_pct,
        sc_kick_rate=sched.kickdown_rate_pct_per_s, sc_kick_release=sched.kickdown_release_pct,
        sc_kick_vmax=sched.kickdown_speed_max_kmh, sc_rate_tau=sched.pedal_rate_filter_s,
        sc_rate_alpha=1.0 - math.exp(-sample_s / sched.pedal_rate_filter_s),
        sc_power_on=sched.power_on_pedal_min_pct, dn_gain=sched.downshift_gain_scale,
        sc_lift_rate=sched.liftfoot_rate_pct_per_s, po_ref_T=sched.power_off_ref_duration_s,
        po_fill_margin=sched.power_off_fill_margin_kpa, dn_band=sched.downshift_release_band_kpa,
        dn_wf_alpha=1.0 - math.exp(-sample_s / sched.downshift_sync_filter_s),
        po_fill_ramp=sched.power_off_fill_ramp_kpa_per_s, po_bite=sched.power_off_bite_slip_rad_s,
        po_fill_max=sched.power_off_fill_max_s, sc_coast_lead=sched.coast_downshift_lead_s,
        sc_coast_margin=sched.coast_downshift_margin_kmh, sc_v_tau=sched.decel_filter_s,
        sc_v_alpha=1.0 - math.exp(-sample_s / sched.decel_filter_s),
    )


_NONE, _UP, _DOWN, _KICK = (int(r) for r in (ShiftReason.NONE, ShiftReason.UP_LINE, ShiftReason.DOWN_LINE,
                                             ShiftReason.KICKDOWN))
_HELD_TIME, _HELD_HUNT, _HELD_SEL, _HELD_FAULT, _HELD_LIFT = (
    int(r) for r in (ShiftReason.HELD_MIN_TIME, ShiftReason.HELD_HUNTING, ShiftReason.HELD_SELECTOR,
                     ShiftReason.HELD_FAULT, ShiftReason.HELD_LIFT_FOOT))


@njit(cache=True, inline="always")
def decide(c, s, t, pedal, v_kmh, selector, ok, running, up_kmh, down_kmh):
    """One sample of the schedule: sets s.sc_req (the gear asked for) and s.sc_reason (why,
    or why a wanted shift is held). ``ok``: the driver's demand and the speeds are valid;
    ``running``: a shift (or its abort) runs, whose target is s.target_gear. The pedal filter
    runs every sample, whatever else."""
    if s.sc_init == 0:
        s.sc_pf = pedal
        s.sc_vf = v_kmh
        s.sc_init = 1
    s.sc_pf = s.sc_pf + c.sc_rate_alpha * (pedal - s.sc_pf)
    rate = (pedal - s.sc_pf) / c.sc_rate_tau
    s.sc_vf = s.sc_vf + c.sc_v_alpha * (v_kmh - s.sc_vf)
    if pedal < c.sc_power_on:  # coasting: 2->1 earlier the harder the car brakes
        decel = (s.sc_vf - v_kmh) / c.sc_v_tau  # km/h per s
        if decel > 0.0:
            down_kmh = max(down_kmh, min(down_kmh + c.sc_coast_lead * decel, up_kmh - c.sc_coast_margin))
    if pedal >= c.sc_kick_pct and rate >= c.sc_kick_rate and s.gear == 2 and not running:
        s.sc_kick = 1
    elif pedal < c.sc_kick_pct - c.sc_kick_release:
        s.sc_kick = 0
    if running:
        s.sc_req = s.target_gear
        # a 2->1 called off: no kickdown latched, and at this pedal 2nd is above the up line (the
        # driver lifted off); the sequencer goes back to 2nd if it has not begun to lock up
        if ok and s.target_gear < s.gear and s.sc_kick == 0 and v_kmh >= up_kmh:
            s.sc_req, s.sc_reason = s.gear, _UP
        return
    gear = s.gear
    s.sc_req = gear
    if not ok:
        s.sc_reason = _HELD_FAULT
        return
    want, why = gear, _NONE
    if gear == 1 and v_kmh >= up_kmh:
        want, why = 2, _UP
    elif gear == 2 and s.sc_kick != 0 and v_kmh < c.sc_kick_vmax:
        want, why = 1, _KICK
    elif gear == 2 and v_kmh < down_kmh:
        want, why = 1, _DOWN
    if want == gear:
        s.sc_reason = _NONE
        return
    d = 1 if want > gear else -1
    in_gear = t - s.sc_gear_t0
    if d > 0 and selector != SELECTOR_D:
        s.sc_reason = _HELD_SEL
    elif s.sc_shifted != 0 and in_gear < c.sc_min_gear_s:
        s.sc_reason = _HELD_TIME
    elif (why != _KICK and s.sc_last_dir == -d and in_gear < c.sc_hunt_s
          and abs(pedal - s.sc_last_pedal) < c.sc_hunt_band):
        s.sc_reason = _HELD_HUNT
    elif d > 0 and rate <= -c.sc_lift_rate:
        s.sc_reason = _HELD_LIFT
    else:
        s.sc_req, s.sc_reason = want, why


@njit(cache=True, inline="always")
def shift_started(s, pedal):
    """The sequencer started the shift the schedule asked for: remember where from."""
    s.sc_from_gear = s.gear
    s.sc_start_pedal = pedal


@njit(cache=True, inline="always")
def back_in_idle(s, t):
    """A shift (or its abort) ended in IDLE: a gear change starts the time in gear and the
    hunting window; a return to the gear it started from (an abort) starts neither."""
    if s.gear != s.sc_from_gear:
        s.sc_last_dir = 1 if s.gear > s.sc_from_gear else -1
        s.sc_gear_t0 = t
        s.sc_shifted = 1
        s.sc_last_pedal = s.sc_start_pedal
        s.sc_from_gear = s.gear
        s.sc_kick = 0  # a kickdown is for the gear it was asked in


@njit(cache=True)
def decide_at(C, S, i, t, pedal, v_kmh, selector, ok, running, up_kmh, down_kmh):
    """``decide`` on variant i of the core's arrays (tests, tools: a record is not passed by reference)."""
    decide(C[i], S[i], t, pedal, v_kmh, selector, ok, running, up_kmh, down_kmh)


@njit(cache=True)
def shift_started_at(S, i, pedal):
    shift_started(S[i], pedal)


@njit(cache=True)
def back_in_idle_at(S, i, t):
    back_in_idle(S[i], t)
