"""The shift schedule (tcu/shift_schedule.py): its file, and its compiled step driven through
simulated time on a one-row set of the logic's arrays; then the logic (tcu.core.step) using it.
Time is stepped at the TCU's 1 ms sample; nothing sleeps."""
from __future__ import annotations

import dataclasses

import pytest

from tcu import core
from tcu.calibration import Calibration, CalibrationError, load_calibration
from tcu.logic import TcuInputs, TcuLogic
from tcu.phases import ControllerKind, ShiftPhase, ShiftReason, ShiftType
from tcu.shift_schedule import (DEFAULT_SHIFT_SCHEDULE_PATH, ShiftSchedule, back_in_idle_at, decide_at,
                                load_shift_schedule, shift_started_at)

CAL = Calibration()
SCHED = ShiftSchedule()
T = 1e-3
P, R, N, D = 0, 1, 2, 3
KMH_TO_OUTPUT_RAD_S = CAL.design_model.final_drive_ratio / CAL.design_model.wheel_radius_m / 3.6


class Schedule:
    """The compiled schedule on its own: the core's arrays for one TCU, stepped 1 ms at a time.
    ``shift(to)`` is a shift the sequencer made (start, then the gear reached at ``end``)."""

    def __init__(self, sched: ShiftSchedule = SCHED, gear: int = 1) -> None:
        self.a = core.build([CAL], [ControllerKind.OFB_INT], [sched])
        self.a.s["gear"][0] = self.a.s["target_gear"][0] = gear
        self.a.s["sc_from_gear"][0] = gear
        self.t = 0.0

    def up(self, pedal):
        return core.lookup(self.a.tx, self.a.ty, self.a.tn, 0, core.T_UP, pedal)

    def down(self, pedal):
        return core.lookup(self.a.tx, self.a.ty, self.a.tn, 0, core.T_DOWN, pedal)

    def step(self, pedal, v_kmh, selector=D, ok=True, running=False):
        decide_at(self.a.c, self.a.s, 0, self.t, pedal, v_kmh, selector, ok, running, self.up(pedal), self.down(pedal))
        self.t += T
        return int(self.a.s["sc_req"][0]), ShiftReason(int(self.a.s["sc_reason"][0]))

    def hold(self, seconds, pedal, v_kmh, **kw):
        """Step for ``seconds``; the (request, reason) of every step."""
        return [self.step(pedal, v_kmh, **kw) for _ in range(round(seconds / T))]

    def shift(self, to, pedal, duration_s=0.5):
        shift_started_at(self.a.s, 0, pedal)
        self.a.s["target_gear"][0] = to
        self.hold(duration_s, pedal, 20.0, running=True)
        self.a.s["gear"][0] = to
        back_in_idle_at(self.a.s, 0, self.t)


# --- the file ------------------------------------------------------------------------------
def test_shipped_file_is_the_defaults_and_fits_the_calibration():
    assert load_shift_schedule(calibration=load_calibration()) == ShiftSchedule()
    # the file gives every key (one source of truth: a default changed in one place fails here)
    text = DEFAULT_SHIFT_SCHEDULE_PATH.read_text()
    for f in dataclasses.fields(ShiftSchedule):
        assert f"\n{f.name} = " in text, f.name


@pytest.mark.parametrize("body, words", [
    ("[shift_schedule]\nmin_time_in_gear = 1.0\n", "unknown key 'shift_schedule.min_time_in_gear'"),
    ("[shift]\n", "unknown section 'shift'"),
    ("[shift_schedule]\nhunting_window_s = 'long'\n", "'shift_schedule.hunting_window_s' must be a number"),
    ("[shift_schedule]\nkickdown_pedal_pct = 120.0\n", "'shift_schedule.kickdown_pedal_pct' must be in [0, 100]"),
    ("[shift_schedule]\ndownshift_pedal_pct = [0.0, 50.0, 20.0, 90.0, 100.0]\n", "strictly increasing"),
    # the down line must stay hysteresis_min_kmh below the up line (28 km/h at 50 %)
    ("[shift_schedule]\ndownshift_speed_kmh = [8.0, 11.0, 25.0, 28.0, 30.0]\n",
     "at least hysteresis_min_kmh (4) below the upshift line (28 km/h at 50 %), got 25 km/h"),
    ("[shift_schedule\n", "not valid TOML"),
])
def test_bad_file_is_one_line_naming_the_key(tmp_path, body, words):
    path = tmp_path / "s.toml"
    path.write_text(body)
    with pytest.raises(CalibrationError) as exc:
        load_shift_schedule(path, load_calibration())
    msg = str(exc.value)
    assert words in msg and str(path) in msg and "\n" not in msg, msg


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        load_shift_schedule(tmp_path / "none.toml")


# --- the lines and their hysteresis -----------------------------------------------------------
def test_upshift_at_the_calibrations_up_line():
    s = Schedule()
    up = s.up(50.0)
    assert up == 28.0  # the calibration's line, not a copy
    assert s.step(50.0, up - 0.01) == (1, ShiftReason.NONE)
    assert s.step(50.0, up) == (2, ShiftReason.UP_LINE)


def test_hysteresis_between_the_lines():
    s = Schedule(gear=2)
    up, down = s.up(50.0), s.down(50.0)
    assert up - down >= SCHED.hysteresis_min_kmh
    # in 2nd, anywhere between the lines: nothing asked for, for as long as it lasts
    for v in (down, (up + down) / 2, up - 0.01, up + 5):
        assert set(s.hold(0.2, 50.0, v)) == {(2, ShiftReason.NONE)}, v
    assert s.step(50.0, down - 0.01) == (1, ShiftReason.DOWN_LINE)
    # and in 1st between them: no upshift
    s1 = Schedule(gear=1)
    assert set(s1.hold(0.2, 50.0, (up + down) / 2)) == {(1, ShiftReason.NONE)}


# --- the guards ---------------------------------------------------------------------------------
def _braking(s, v0_kmh, decel_kmh_s, pedal=0.0):
    """Speed falling from v0 at a steady deceleration, 1 ms a step, until 2->1 is asked for;
    the speed there (None: not before 1 km/h)."""
    v = v0_kmh
    while v > 1.0:
        req, _ = s.step(pedal, v)
        if req == 1:
            return v
        v -= decel_kmh_s * T
    return None


def test_the_coast_downshift_comes_earlier_the_harder_the_car_brakes():
    """Off the pedal the down line (8 km/h) rises by coast_downshift_lead_s (0.35 s) times the
    deceleration, at most coast_downshift_margin_kmh (1) below the up line (15 km/h at 0 %):
    at 2 km/h/s about 8.7, at 12 (15 bar) about 12.2, at 40 capped at 14. Tolerance: the
    deceleration's first-order estimate (0.1 s) has settled within 0.05 km/h by then."""
    assert _braking(Schedule(gear=2), 20.0, 2.0) == pytest.approx(8.0 + 0.35 * 2.0, abs=0.05)
    assert _braking(Schedule(gear=2), 20.0, 12.0) == pytest.approx(8.0 + 0.35 * 12.0, abs=0.05)
    assert _braking(Schedule(gear=2), 20.0, 40.0) == pytest.approx(14.0, abs=0.05)
    # rolling at a steady speed just above the down line: nothing asked for, and just below it
    # the request (the line as it is, not raised); 1 s is ten times the deceleration's lag
    s = Schedule(gear=2)
    assert set(s.hold(1.0, 0.0, 8.05)) == {(2, ShiftReason.NONE)}
    assert s.step(0.0, 7.99)[0] == 1
    # with the pedal pressed: the down line as it is
    pressed = _braking(Schedule(gear=2), 20.0, 12.0, pedal=20.0)
    assert pressed == pytest.approx(11.0, abs=0.05)  # the down line at 20 %, not raised
    # off: lead 0
    off = dataclasses.replace(SCHED, coast_downshift_lead_s=0.0)
    assert _braking(Schedule(off, gear=2), 20.0, 12.0) == pytest.approx(8.0, abs=0.02)


def test_no_request_while_a_shift_runs():
    s = Schedule(gear=1)
    s.a.s["target_gear"][0] = 2
    # far below the down line and above the up line alike: the running shift's target
    assert {r for r, _ in s.hold(0.1, 50.0, 5.0, running=True)} == {2}
    assert {r for r, _ in s.hold(0.1, 50.0, 60.0, running=True)} == {2}


def test_minimum_time_in_gear_then_hunting_guard_then_the_downshift():
    """Upshift ends at t0; the vehicle then sits below the down line with a steady pedal: held
    for min_time_in_gear_s (held_min_time), then until hunting_window_s (held_hunting), then
    asked for."""
    s = Schedule(gear=1)
    s.shift(2, pedal=50.0)
    t0 = s.t
    v = s.down(50.0) - 2.0
    got = s.hold(SCHED.hunting_window_s + 0.2, 50.0, v)
    times = [t0 + j * T for j in range(len(got))]
    first_ask = next(t for t, g in zip(times, got) if g[0] == 1)
    assert {g for t, g in zip(times, got) if t - t0 < SCHED.min_time_in_gear_s - 1e-9} == {
        (2, ShiftReason.HELD_MIN_TIME)}
    assert {g for t, g in zip(times, got)
            if SCHED.min_time_in_gear_s + 1e-9 < t - t0 < SCHED.hunting_window_s - 1e-9} == {
        (2, ShiftReason.HELD_HUNTING)}
    assert first_ask - t0 == pytest.approx(SCHED.hunting_window_s, abs=1.5 * T)
    assert got[-1] == (1, ShiftReason.DOWN_LINE)


def test_a_changed_pedal_is_not_hunting():
    s = Schedule(gear=1)
    s.shift(2, pedal=50.0)
    t0 = s.t
    pedal = 50.0 - SCHED.hunting_pedal_band_pct - 5.0  # the driver lifted: a new demand
    got = s.hold(SCHED.min_time_in_gear_s + 0.01, pedal, s.down(pedal) - 2.0)
    assert got[-1] == (1, ShiftReason.DOWN_LINE)
    assert ShiftReason.HELD_HUNTING not in {why for _, why in got}
    assert s.t - t0 < SCHED.hunting_window_s


def test_no_up_down_up_on_a_steady_pedal():
    """A pedal held at 50 % and a vehicle speed swinging across both lines every 0.4 s for 10 s:
    after the first upshift (at the sequencer's speed of 0.5 s a shift), shifts alternate at
    most once per hunting window."""
    s = Schedule(gear=1)
    shifts = []
    for j in range(round(10.0 / T)):
        t = j * T
        v = 23.0 + 12.0 * (1 if (t // 0.4) % 2 == 0 else -1)  # 35 and 11 km/h: beyond both lines
        req, _ = s.step(50.0, v)
        if req != int(s.a.s["gear"][0]):
            shifts.append((round(s.t, 3), req))
            s.shift(req, 50.0)
    assert shifts and shifts[0][1] == 2
    gaps = [b[0] - a[0] for a, b in zip(shifts, shifts[1:])]
    assert all(g >= SCHED.hunting_window_s for g in gaps), shifts


def test_kickdown_on_a_fast_pedal_rise_only():
    v = 32.0  # above the down line at full pedal (30 km/h), below kickdown_speed_max_kmh
    assert Schedule().down(100.0) < v < SCHED.kickdown_speed_max_kmh
    # a slow rise to 100 % over 2 s (50 %/s): no downshift
    s = Schedule(gear=2)
    s.hold(0.5, 30.0, v)
    got = [s.step(30.0 + 70.0 * min(j * T / 2.0, 1.0), v) for j in range(round(3.0 / T))]
    assert {g for g in got} == {(2, ShiftReason.NONE)}
    # the same rise in 50 ms: kickdown, and it stays asked for while the pedal stays down
    s = Schedule(gear=2)
    s.hold(0.5, 30.0, v)
    got = [s.step(30.0 + 70.0 * min(j * T / 0.05, 1.0), v) for j in range(round(1.0 / T))]
    j0 = next(j for j, g in enumerate(got) if g == (1, ShiftReason.KICKDOWN))
    assert j0 * T < 0.05 and set(got[j0:]) == {(1, ShiftReason.KICKDOWN)}
    # released: the pedal below kickdown_pedal_pct - kickdown_release_pct ends it
    assert s.step(SCHED.kickdown_pedal_pct - SCHED.kickdown_release_pct - 1.0, v)[0] == 2
    # too fast for 1st: no kickdown above kickdown_speed_max_kmh
    s = Schedule(gear=2)
    s.hold(0.5, 30.0, 50.0)
    got = [s.step(30.0 + 70.0 * min(j * T / 0.05, 1.0), 50.0) for j in range(round(0.5 / T))]
    assert {r for r, _ in got} == {2}


def test_lift_foot_holds_the_upshift_until_the_pedal_settles():
    """In 1st at 34 km/h (above the up line below 70 %): the pedal falls from 100 % to 0 at
    300 %/s. While it falls faster than liftfoot_rate_pct_per_s the upshift waits (reason
    held_lift_foot); once it rests the upshift is asked for, typed by the pedal at rest. A
    pedal falling slower than that rate is not held."""
    v = 34.0
    s = Schedule(gear=1)
    assert s.up(70.0) == pytest.approx(v)
    s.hold(0.5, 100.0, v)
    fall_s = 100.0 / 300.0
    got = [s.step(max(100.0 - 300.0 * j * T, 0.0), v) for j in range(round(0.6 / T))]
    asked = next(j for j, g in enumerate(got) if g[0] == 2)
    held = [j for j, g in enumerate(got) if g[1] is ShiftReason.HELD_LIFT_FOOT]
    # held from where the line is crossed to after the pedal reached 0 (the rate's lag settles
    # within a few pedal_rate_filter_s): the request comes at pedal 0
    assert held and held[0] * T < 0.11 and held[-1] + 1 == asked
    assert fall_s < asked * T < fall_s + 3 * SCHED.pedal_rate_filter_s
    assert got[asked] == (2, ShiftReason.UP_LINE)
    # the same fall at 50 %/s: never held, asked where the line is crossed (70 %, at 0.6 s)
    s = Schedule(gear=1)
    s.hold(0.5, 100.0, v)
    got = [s.step(max(100.0 - 50.0 * j * T, 0.0), v) for j in range(round(1.0 / T))]
    assert ShiftReason.HELD_LIFT_FOOT not in {r for _, r in got}
    asked = next(j for j, g in enumerate(got) if g[0] == 2)
    assert 0.59 < asked * T < 0.61


def test_kickdown_is_not_held_as_hunting():
    s = Schedule(gear=1)
    s.shift(2, pedal=30.0)
    s.hold(SCHED.min_time_in_gear_s, 30.0, 32.0)
    got = [s.step(30.0 + 70.0 * min(j * T / 0.05, 1.0), 32.0) for j in range(round(0.1 / T))]
    assert (1, ShiftReason.KICKDOWN) in got  # within the hunting window, with a pedal that rose


@pytest.mark.parametrize("selector", [P, R, N])
def test_no_upshift_outside_d(selector):
    s = Schedule(gear=1)
    assert set(s.hold(0.5, 50.0, 60.0, selector=selector)) == {(1, ShiftReason.HELD_SELECTOR)}
    assert s.step(50.0, 60.0, selector=D) == (2, ShiftReason.UP_LINE)
    # a downshift is still asked for in N (1st is there when D comes back)
    s2 = Schedule(gear=2)
    assert s2.step(0.0, 3.0, selector=N) == (1, ShiftReason.DOWN_LINE)


def test_invalid_driver_demand_holds_the_gear():
    for gear, v in ((1, 60.0), (2, 3.0)):
        s = Schedule(gear=gear)
        assert set(s.hold(0.2, 50.0, v, ok=False)) == {(gear, ShiftReason.HELD_FAULT)}


def test_an_aborted_shift_does_not_start_the_time_in_gear():
    """ABORT_RETURN comes back to 1st: the upshift is asked for again at once, as before."""
    s = Schedule(gear=1)
    s.shift(1, pedal=90.0)  # started for 2nd, back in 1st
    assert s.step(90.0, 60.0) == (2, ShiftReason.UP_LINE)


def test_deterministic():
    def run():
        s = Schedule(gear=2)
        return [s.step(30.0 + 70.0 * ((j // 300) % 2), 20.0 + (j % 700) * 0.02) for j in range(3000)]
    assert run() == run()


# --- the logic using it -----------------------------------------------------------------------
def _inputs(t, v_kmh, pedal, selector=D, driver_valid=True):
    w_out = v_kmh * KMH_TO_OUTPUT_RAD_S
    return TcuInputs(t, 1.5 * w_out, 0.5 * w_out, 1.5 * w_out + 20.0, w_out, pedal, 100.0,
                     pedal_pct=pedal, selector=selector, driver_valid=driver_valid)


def test_logic_starts_the_upshift_when_the_schedule_asks_and_reports_it():
    lg = TcuLogic(CAL, "ofb-int")
    seen = []
    for j in range(600):
        t = j * T
        sel = N if t < 0.3 else D  # in N above the up line, D from 0.3 s
        o = lg.step(_inputs(t, 45.0, 90.0, selector=sel))
        seen.append((round(t, 3), o.shift_phase, o.requested_gear, o.shift_type, o.shift_reason))
        if o.shift_phase is not ShiftPhase.IDLE:
            break
    t_start, phase, req, typ, why = seen[-1]
    assert phase is ShiftPhase.FILL and t_start == 0.3 and req == 2
    assert (typ, why) == (ShiftType.POWER_ON_UP, ShiftReason.UP_LINE)
    assert {s[4] for s in seen[:-1]} == {ShiftReason.HELD_SELECTOR}


def test_logic_lift_foot_upshift_is_typed_power_off():
    lg = TcuLogic(CAL, "ofb-int")
    o = lg.step(_inputs(0.0, 20.0, 2.0))  # above the up line at 2 % (15.3 km/h)
    assert o.shift_phase is ShiftPhase.FILL and o.shift_type == ShiftType.POWER_OFF_UP


def test_logic_invalid_driver_demand_no_shift_and_flagged():
    lg = TcuLogic(CAL, "ofb-int")
    for j in range(200):
        o = lg.step(_inputs(j * T, 45.0, 90.0, driver_valid=False))
        assert o.shift_phase is ShiftPhase.IDLE and o.current_gear == 1
        assert o.fault_driver and o.shift_inhibit and o.shift_reason == ShiftReason.HELD_FAULT
    o = lg.step(_inputs(0.2, 45.0, 90.0))
    assert o.shift_phase is ShiftPhase.FILL and not o.fault_driver


def test_logic_schedule_from_its_own_file(tmp_path):
    """A schedule file reaches the logic: a higher up line is not a calibration change."""
    path = tmp_path / "s.toml"
    path.write_text("[shift_schedule]\nkickdown_pedal_pct = 95.0\n")
    sched = load_shift_schedule(path, CAL)
    lg = TcuLogic(CAL, "ofb-int", schedule=sched)
    assert lg.arrays.c["sc_kick_pct"][0] == 95.0
    assert TcuLogic(CAL, "ofb-int").arrays.c["sc_kick_pct"][0] == SCHED.kickdown_pedal_pct
