"""The TCU's frames: PLANT_* frames -> the logic's inputs, the logic's outputs -> TCU_* frames,
through the node layer (dbc.node.frame_io: receive by ID, E2E, plausibility, timeouts, counters)
and the DBC only. No clock, no bus: receive time is passed in, frames are returned.

The TCU uses PLANT_Speeds (1 ms), PLANT_Powertrain (10 ms: OutputSpeed, ThrottlePos,
EngineTorque), DRIVER_Demand (10 ms: AccelPedal, BrakePressure, Selector) and PLANT_Time (the
plant's step, for the log and lockstep). Only the ``sf`` controller, which is allowed the
truth, receives and decodes PLANT_Truth (PressureB). ``driver=False`` is a TCU on a bus without
DRIVER_Demand (the traces recorded before it existed): the pedal is then ThrottlePos, the
selector D.

The driver's demand is valid once a frame came, while the last one was accepted and until it
times out: a rejected frame (E2E, SecOC, length, a value out of range or a selector value
outside the table) or a timeout gives the logic the substitute (pedal 0; it holds the gear).

The message set is the bus profile's (dbc.profiles): the messages are looked up by their
signals where a profile may have moved them (SimTime: PLANT_Time, or PLANT_Truth in
fd-secoc), and periods come from its DBC. With SecOC the speeds' step is their authentic
freshness value, and the command's freshness is one more than that of the speeds in use.

``speeds_valid`` handed to the logic is False when PLANT_Speeds or PLANT_Powertrain (it
carries OutputSpeed) is timed out, and, for ``sf``, when PLANT_Truth has not come for
``timeout_periods`` ms.
"""
from __future__ import annotations

from dataclasses import dataclass

import can
import numpy as np

from dbc.codec import Codec, counter_signal
from dbc.e2e import SAMPLING_TOLERANCE_PERIODS
from dbc.messages import (DEBUG, DRIVER, POWERTRAIN, SAMPLE_S, SPEEDS, STATUS, TIME, TRUTH, VALVE_CMD, carrier,
                          driver_message, period_ticks)
from dbc.node.frame_io import FrameCounters, NodeIO
from dbc.secoc import EPOCH_SHIFT, STEP_MASK

from . import core
from .logic import TcuInputs, TcuOutputs
from .phases import ControllerKind, ShiftPhase

__all__ = ["TcuCanIO", "tcu_receives", "phase_choice", "outputs_row", "STATUS_PERIOD_TICKS"]

STATUS_PERIOD_TICKS = period_ticks(STATUS)
_O = core.O


def phase_choice(phase: ShiftPhase) -> str:
    """DBC ShiftPhase value name for a logic phase (the DBC value table uses the same
    integers and lower-case names, checked by a test)."""
    return phase.name.lower()


def outputs_row(out: TcuOutputs | np.ndarray) -> np.ndarray:
    """The logic's outputs as a row (tcu.core.OUTPUT_FIELDS order)."""
    if isinstance(out, np.ndarray):
        return out
    return np.array([float(getattr(out, f)) for f in core.OUTPUT_FIELDS])


SELECTOR_D = 3  # DRIVER_Demand.Selector's value of D
SELECTORS = frozenset(range(4))  # P, R, N, D


@dataclass
class _Latest:
    turbine: float = 0.0
    slip: float = 0.0
    engine: float = 0.0
    output_speed: float = 0.0
    throttle: float = 0.0
    engine_torque: float = 0.0
    pressure_b: float | None = None
    truth_s: float | None = None
    sim_step: int = -1  # plant step of the last SimTime
    speeds_step: int = -1  # plant step of the speeds in use (the SimTime before them)
    speeds_rx_ts: float | None = None  # bus timestamp of the speeds frame in use
    speeds_fv: int | None = None  # SecOC: the full freshness value of the speeds in use
    speeds_counter: int = -1  # E2E alive counter of the speeds in use
    speeds_new: bool = False  # a valid speeds frame came since the logic's last inputs
    time_fresh: bool = False  # a SimTime came since the last speeds
    pedal: float = 0.0
    brake: float = 0.0
    selector: int = SELECTOR_D
    driver_seen: bool = False  # a valid DRIVER_Demand came
    driver_bad: bool = False  # the last DRIVER_Demand was rejected


def tcu_receives(kind: ControllerKind, db=None, driver: bool = False) -> tuple[str, ...]:
    """The messages the TCU receives: the speeds, the powertrain frame, the driver's demand and
    SimTime's message; only ``sf``, which is allowed the truth, takes PLANT_Truth (where SimTime
    travels in PLANT_Truth, every controller receives it and only ``sf`` reads its pressure)."""
    names = (SPEEDS, POWERTRAIN) + ((driver_message(db),) if driver else ()) + (carrier("SimTime", db),) + \
        ((TRUTH,) if kind is ControllerKind.SF else ())
    return tuple(dict.fromkeys(names))


class TcuCanIO:
    """TCU receive path (frames -> inputs) and send path (outputs -> frames)."""

    def __init__(self, controller: ControllerKind | str = ControllerKind.OFB_INT, *,
                 timeout_periods: int = 3, start_s: float | None = 0.0, codec: Codec | None = None,
                 valve_max_a: float = 1.0, valve_min_a: float = 0.0, db=None,
                 secoc_key: bytes | None = None, driver: bool = False) -> None:
        self.kind = ControllerKind.parse(controller) if isinstance(controller, str) else controller
        codec = codec or Codec(db, timeout_periods=timeout_periods, start_s=start_s, secoc_key=secoc_key)
        db = codec.db
        self.io = NodeIO("TCU", tcu_receives(self.kind, db, driver), timeout_periods=timeout_periods,
                         start_s=start_s, codec=codec)
        self.driver = driver
        # the driver's demand: DRIVER_Demand, or where a profile carries it (fd-secoc: PLANT_Powertrain)
        self.driver_msg = driver_message(db) if driver else None
        self.driver_id = codec.frame_id(self.driver_msg) if driver else None
        self.time_name = carrier("SimTime", db)
        self.status_ticks = period_ticks(STATUS, db)
        self.debug_ticks = period_ticks(DEBUG, db)
        # the loop figures saturate at their signals' DBC maxima (not clipped and counted as errors)
        status = db.get_message_by_name(STATUS)
        self.overruns_max = int(status.get_signal_by_name("LoopOverruns").maximum)
        self.loop_time_max_us = float(status.get_signal_by_name("LoopTimeMax").maximum)
        self.secured = codec.secured(VALVE_CMD)
        self._speeds_verifier = codec.secoc_verifiers.get(SPEEDS)
        self._speeds_counter = counter_signal(SPEEDS)
        self._cmd_fv = -1  # SecOC: the last command's freshness value
        self.latest = _Latest()
        self.truth_timeout_s = timeout_periods * SAMPLE_S
        self.start_s = start_s
        self.valve_max_a, self.valve_min_a = valve_max_a, valve_min_a
        self._truth_timed_out = False
        self.truth_timeouts = 0
        self._fresh_s = 0.0  # t_s when the speeds in use were first used
        c = self.io.codec
        self.ids = {n: c.frame_id(n) for n in (SPEEDS, POWERTRAIN, TRUTH, TIME) if c.has(n)}
        self.controller_choice = self.kind.name.lower()

    @property
    def counters(self) -> FrameCounters:
        return self.io.counters

    @property
    def receives(self) -> tuple[str, ...]:
        return self.io.uses

    # --- receive ------------------------------------------------------------------------
    def receive(self, frame: can.Message, now_s: float) -> str | None:
        """Take one received frame; return its message name if it was valid and used."""
        d = self.io.receive(frame, now_s)
        if d is None:
            if frame.arbitration_id == self.driver_id and not frame.is_extended_id:
                self.latest.driver_bad = True  # rejected: the substitute until a good one comes
            return None
        s, L = d.signals, self.latest
        if d.name == self.driver_msg:
            sel = s["Selector"]
            if sel not in SELECTORS:  # not in the value table: a bad frame (the range check skips it)
                self.io.counters.out_of_range[d.name] += 1
                self.io.e2e_since_status[d.name] = True
                L.driver_bad = True
                return None
            L.pedal, L.brake, L.selector = s["AccelPedal"], s["BrakePressure"], int(sel)
            L.driver_seen, L.driver_bad = True, False
            if d.name == DRIVER:
                return d.name
        if d.name == SPEEDS:
            L.turbine, L.slip, L.engine = s["TurbineSpeed"], s["ClutchBSlip"], s["EngineSpeed"]
            if d.freshness is not None:  # SecOC: the authentic step of these speeds
                L.speeds_fv = d.freshness
                L.speeds_step = L.sim_step = d.freshness & STEP_MASK
            elif L.time_fresh or L.speeds_step < 0:
                L.speeds_step = L.sim_step
            else:  # SimTime decimated (classic-500k): the plant sends speeds every step
                L.speeds_step = L.sim_step = L.speeds_step + 1
            L.time_fresh = False
            L.speeds_rx_ts = frame.timestamp
            L.speeds_counter = s.get(self._speeds_counter, -1)
            L.speeds_new = True
            return d.name
        if d.name == self.time_name:
            L.sim_step = int(round(s["SimTime"] / SAMPLE_S))
            L.time_fresh = True
            v = self._speeds_verifier
            if v is not None:  # the resynchronisation hint (dbc.secoc): only picks a candidate
                epoch = (L.speeds_fv >> EPOCH_SHIFT) if L.speeds_fv is not None else 0
                v.hint = (epoch << EPOCH_SHIFT) | (L.sim_step & STEP_MASK)
        if d.name == POWERTRAIN:
            L.output_speed, L.throttle, L.engine_torque = s["OutputSpeed"], s["ThrottlePos"], s["EngineTorque"]
        elif d.name == TRUTH and self.kind is ControllerKind.SF:
            L.pressure_b, L.truth_s = s["PressureB"], now_s
            self._truth_timed_out = False
        return d.name

    @property
    def truth_timed_out(self) -> bool:
        """``sf``: PLANT_Truth was missing at the last judgement (fill_inputs)."""
        return self._truth_timed_out

    def _truth_missing(self, now_s: float) -> bool:
        base = self.latest.truth_s if self.latest.truth_s is not None else self.start_s
        missing = base is None or now_s - base > self.truth_timeout_s + SAMPLING_TOLERANCE_PERIODS * SAMPLE_S
        if missing and not self._truth_timed_out and base is not None:
            self.truth_timeouts += 1
            self.io.counters.timeouts[TRUTH] = self.truth_timeouts
        self._truth_timed_out = missing
        return missing

    def faults(self, now_s: float) -> dict:
        return {"speed_timeout": self.io.timed_out(SPEEDS, now_s),
                "powertrain_timeout": self.io.timed_out(POWERTRAIN, now_s),
                "driver_timeout": self.driver and self.io.timed_out(self.driver_msg, now_s),
                "truth_timeout": self._truth_missing(now_s) if self.kind is ControllerKind.SF else False}

    def driver_valid(self, now_s: float) -> bool:
        """The driver's demand may be used: a frame came, the last was good, none timed out."""
        L = self.latest
        return not self.driver or (L.driver_seen and not L.driver_bad
                                   and not self.io.timed_out(self.driver_msg, now_s))

    def fill_inputs(self, row: np.ndarray, t_s: float, now_s: float, sample_age_s: float | None = None) -> bool:
        """Write the logic's input row (tcu.core.INPUT_FIELDS) for sample time t_s, judging
        timeouts on the receive clock now_s; returns speeds_valid. The speeds' age: as given,
        else the time since they were first used (a sample is its first step's)."""
        io = self.io
        valid = not (io.timed_out(SPEEDS, now_s) | io.timed_out(POWERTRAIN, now_s)
                     | (self.kind is ControllerKind.SF and self._truth_missing(now_s)))
        L = self.latest
        p = L.pressure_b if L.pressure_b is not None else (0.0 if self.kind is ControllerKind.SF else np.nan)
        if L.speeds_new:  # a sample is this step's when it is first used
            L.speeds_new, self._fresh_s = False, t_s
        row[0], row[1], row[2], row[3], row[4] = t_s, L.turbine, L.slip, L.engine, L.output_speed
        row[5], row[6], row[7], row[8] = L.throttle, L.engine_torque, p, 1.0 if valid else 0.0
        row[9] = t_s - self._fresh_s if sample_age_s is None else sample_age_s
        if self.driver:
            row[10], row[11], row[12] = L.pedal, L.brake, L.selector
            row[13] = 1.0 if self.driver_valid(now_s) else 0.0
        else:  # no driver frame on this bus: the pedal is the throttle, the selector D
            row[10], row[11], row[12], row[13] = L.throttle, 0.0, SELECTOR_D, 1.0
        return valid

    def inputs(self, t_s: float, now_s: float) -> TcuInputs:
        """TcuInputs for the logic at sample time t_s (receive clock now_s for timeouts)."""
        row = np.zeros(len(core.INPUT_FIELDS))
        self.fill_inputs(row, t_s, now_s)
        p = row[7]
        return TcuInputs(*(float(v) for v in row[:7]), pressure_b_kpa=None if p != p else float(p),
                         speeds_valid=bool(row[8]), sample_age_s=float(row[9]), pedal_pct=float(row[10]),
                         brake_bar=float(row[11]), selector=int(row[12]), driver_valid=bool(row[13]))

    # --- send ---------------------------------------------------------------------------
    def command_frame(self, valve_a_a: float, valve_b_a: float) -> can.Message:
        fv = None
        if self.secured:  # one more than the speeds in use, and always more than the last
            fv = self._cmd_fv = max(self._cmd_fv + 1, (self.latest.speeds_fv if self.latest.speeds_fv is not None
                                                       else -1) + 1)
        return self.io.frame(VALVE_CMD, {"ValveA_Current": valve_a_a, "ValveB_Current": valve_b_a}, fv)

    def debug_due(self, tick: int) -> bool:
        return tick % self.debug_ticks == 0

    def status_due(self, tick: int) -> bool:
        return tick % self.status_ticks == 0

    def output_frames(self, out, tick: int, now_s: float, *, loop_overruns: int = 0,
                      loop_time_max_us: float = 0.0) -> list[can.Message]:
        """TCU_ValveCmd every tick, TCU_Debug and TCU_Status when due (their DBC periods);
        ``out``: the logic's output row (or TcuOutputs)."""
        o = outputs_row(out)
        frames = [self.command_frame(o[_O.valve_a_current_a], o[_O.valve_b_current_a])]
        if self.debug_due(tick):
            frames.append(self.debug_frame(o))
        if self.status_due(tick):
            frames.append(self.status_frame(o, now_s, loop_overruns, loop_time_max_us))
        return frames

    def debug_frame(self, o) -> can.Message:
        return self.io.frame(DEBUG, {
            "SlipRef": o[_O.slip_ref_rad_s], "SlipError": o[_O.slip_error_rad_s],
            "PressureB_Est": o[_O.pressure_b_est_kpa], "PressureB_Des": o[_O.pressure_b_des_kpa],
            "IntegralState": o[_O.integral_state]})

    def status_frame(self, o, now_s: float, loop_overruns: int = 0, loop_time_max_us: float = 0.0) -> can.Message:
        return self.io.frame(STATUS, self.status_signals(o, now_s, loop_overruns, loop_time_max_us))

    def status_signals(self, out, now_s: float, loop_overruns: int = 0, loop_time_max_us: float = 0.0) -> dict:
        o = outputs_row(out)
        f = self.faults(now_s)
        e2e, sec = self.io.e2e_since_status, self.io.secoc_since_status
        phase = int(o[_O.shift_phase])
        ub = o[_O.valve_b_current_a]
        saturated = phase == ShiftPhase.INERTIA and (ub >= self.valve_max_a - 1e-9 or ub <= self.valve_min_a + 1e-9)
        sig = {
            "CurrentGear": int(o[_O.current_gear]), "TargetGear": int(o[_O.target_gear]),
            "ShiftPhase": phase_choice(ShiftPhase(phase)), "Controller": self.controller_choice,
            "Fault_SpeedTimeout": int(f["speed_timeout"] or f["truth_timeout"]),
            "Fault_SpeedE2E": int(e2e[SPEEDS]),
            "Fault_PowertrainTimeout": int(f["powertrain_timeout"]),
            "Fault_PowertrainE2E": int(e2e[POWERTRAIN]),
            "Fault_ShiftAborted": int(o[_O.shift_aborted]),
            "ShiftInhibit": int(o[_O.shift_inhibit] or phase == ShiftPhase.ABORT_RETURN),
            "ValveSaturated": int(saturated),
            "Fault_SecOC": int(any(sec.values())),
            "LoopOverruns": min(int(loop_overruns), self.overruns_max),
            "LoopTimeMax": min(max(float(loop_time_max_us), 0.0), self.loop_time_max_us),
        }
        # the shift schedule's signals: a TCU on a bus with the driver's frame; without it (the
        # single-shift run of before DRIVER_Demand) 0, so that its frames stay those it sent
        drv = self.driver
        sig.update({
            "Fault_DriverTimeout": int(drv and f["driver_timeout"]),
            "Fault_DriverE2E": int(drv and (e2e[self.driver_msg] or sec[self.driver_msg])),
            "RequestedGear": int(o[_O.requested_gear]) if drv else 0,
            "ShiftType": int(o[_O.shift_type]) if drv else 0,
            "ShiftReason": int(o[_O.shift_reason]) if drv else 0,
        })
        e2e.clear()
        sec.clear()
        return sig

    def report(self) -> dict:
        return self.io.report()
