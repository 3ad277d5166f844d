"""Frames <-> TcuInputs/TcuOutputs (TCU side) and frames <-> ValveCommand/PlantOutputs (plant
side), through ``dbc.codec.Codec`` only. No clock, no bus: receive time is passed in, frames
are returned to the caller to send. Both the TCU process and the plant process use this
module, so that the receive paths (E2E, timeouts, counters) are unit-testable by hand.

Receive policy (both sides): every frame is decoded; an unknown or malformed frame is counted
and dropped; an E2E-protected frame that fails its check (bad CRC or counter jump) is counted
under ``e2e_rejected`` and dropped — its signals are never used. A frame that passes E2E but
carries a value outside its signal's DBC range (e.g. an all-ones "not available" raw value) is
counted under ``out_of_range`` and dropped the same way. Timeouts are the E2E monitors' (no
valid frame for ``timeout_periods`` cycle times, dbc.e2e), extended to "no valid and
plausible frame" for the protected messages.

TCU: ``speeds_valid`` handed to the logic is False when PLANT_Speeds or PLANT_Powertrain
(it carries OutputSpeed) is timed out, and, for the ``sf`` controller, when PLANT_Truth
(the true pressure it needs) has not been received for ``timeout_periods`` ms.
Plant: TCU_ValveCmd timed out -> valves de-energized (0 A), reported in PLANT_Truth.
"""
from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass

import can

from dbc.codec import Codec
from plant_emulator.plant import PlantOutputs, ValveCommand
from tcu.logic import TcuInputs, TcuOutputs
from tcu.phases import ControllerKind, ShiftPhase

__all__ = ["TcuCanIO", "PlantCanIO", "FrameCounters", "phase_choice"]

SPEEDS, POWERTRAIN, TRUTH, TIME = "PLANT_Speeds", "PLANT_Powertrain", "PLANT_Truth", "PLANT_Time"
VALVE_CMD, STATUS, DEBUG = "TCU_ValveCmd", "TCU_Status", "TCU_Debug"
STATUS_PERIOD_TICKS = 10
POWERTRAIN_PERIOD_STEPS = 10
SAMPLE_S = 0.001


def phase_choice(phase: ShiftPhase) -> str:
    """DBC ShiftPhase value name for a logic phase (the DBC value table uses the same
    integers and lower-case names, checked by a test)."""
    return phase.name.lower()


class FrameCounters:
    """sent / received / e2e_rejected / timeouts per message name."""

    def __init__(self) -> None:
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.e2e_rejected: Counter[str] = Counter()
        self.timeouts: Counter[str] = Counter()
        self.out_of_range: Counter[str] = Counter()

    def as_dict(self) -> dict:
        names = sorted(set(self.sent) | set(self.received) | set(self.e2e_rejected) | set(self.timeouts))
        return {n: {"sent": self.sent[n], "received": self.received[n],
                    "e2e_rejected": self.e2e_rejected[n], "timeouts": self.timeouts[n],
                    "out_of_range": self.out_of_range[n]} for n in names}


class _Side:
    """Shared receive bookkeeping."""

    def __init__(self, codec: Codec | None, timeout_periods: int, start_s: float | None) -> None:
        self.codec = codec or Codec(timeout_periods=timeout_periods, start_s=start_s)
        self.counters = FrameCounters()
        self.timeout_periods = timeout_periods
        self.e2e_since_status: defaultdict[str, bool] = defaultdict(bool)
        self._limits: dict[str, list[tuple[str, float | None, float | None]]] = {}
        self._last_ok_s: dict[str, float] = {}       # last valid and plausible frame
        self._implausible_out: dict[str, bool] = {}   # timed out by implausible frames only
        self._extra_timeouts: Counter[str] = Counter()

    def _implausible(self, name: str, signals: dict) -> bool:
        lim = self._limits.get(name)
        if lim is None:
            lim = self._limits[name] = [(sg.name, sg.minimum, sg.maximum) for sg in self.codec.message(name).signals
                                        if not sg.name.endswith(("_CRC", "_Counter"))]
        for sig, lo, hi in lim:
            v = signals.get(sig)
            if not isinstance(v, (int, float)):
                continue
            if v != v or (lo is not None and v < lo - 1e-9) or (hi is not None and v > hi + 1e-9):
                return True
        return False

    def _decode(self, frame: can.Message, now_s: float):
        d = self.codec.decode_frame(frame, now_s)
        if d is None:
            return None
        self.counters.received[d.name] += 1
        if not d.valid:
            self.counters.e2e_rejected[d.name] += 1
            self.e2e_since_status[d.name] = True
            return None
        if self._implausible(d.name, d.signals):
            self.counters.out_of_range[d.name] += 1
            self.e2e_since_status[d.name] = True  # "a frame was rejected since the last status"
            return None
        self._last_ok_s[d.name] = now_s
        return d

    def timed_out(self, name: str, now_s: float) -> bool:
        """E2E timeout of a protected message, or valid-but-implausible frames only for as long."""
        out = self.codec.is_timed_out(name, now_s)
        mon = self.codec.monitors[name]
        last_ok = self._last_ok_s.get(name)
        implausible = (not out and last_ok is not None and mon.last_valid_s is not None
                       and mon.last_valid_s > last_ok and now_s - last_ok > mon.timeout_s + 1e-9)
        if implausible and not self._implausible_out.get(name):
            self._extra_timeouts[name] += 1
        self._implausible_out[name] = implausible
        return out or implausible

    def _frame(self, name: str, signals: dict) -> can.Message:
        self.counters.sent[name] += 1
        return self.codec.frame(name, signals)

    def sync_timeouts(self) -> None:
        for name, mon in self.codec.monitors.items():
            if mon.received or mon.timeouts:
                self.counters.timeouts[name] = mon.timeouts + self._extra_timeouts[name]

    def report(self) -> dict:
        self.sync_timeouts()
        out = self.counters.as_dict()
        return {"messages": out, "unknown_frames": self.codec.unknown_frames,
                "malformed_frames": self.codec.malformed_frames, "clipped_values": self.codec.clipped_values}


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
    sim_step: int = -1  # plant step of the last PLANT_Time
    speeds_step: int = -1  # plant step of the speeds in use (PLANT_Time before them)
    speeds_rx_ts: float | None = None  # bus timestamp of the speeds frame in use


class TcuCanIO:
    """TCU receive path (frames -> TcuInputs) and send path (TcuOutputs -> frames)."""

    def __init__(self, controller: ControllerKind | str = ControllerKind.OFB_INT, *,
                 timeout_periods: int = 3, start_s: float | None = 0.0, codec: Codec | None = None,
                 valve_max_a: float = 1.0, valve_min_a: float = 0.0) -> None:
        self.side = _Side(codec, timeout_periods, start_s)
        self.kind = ControllerKind.parse(controller) if isinstance(controller, str) else controller
        self.latest = _Latest()
        self.truth_timeout_s = timeout_periods * SAMPLE_S
        self.start_s = start_s
        self.valve_max_a, self.valve_min_a = valve_max_a, valve_min_a
        self._truth_timed_out = False
        self.truth_timeouts = 0

    @property
    def counters(self) -> FrameCounters:
        return self.side.counters

    def receive(self, frame: can.Message, now_s: float) -> str | None:
        """Take one received frame; return its message name if it was valid and used."""
        d = self.side._decode(frame, now_s)
        if d is None:
            return None
        s, L = d.signals, self.latest
        if d.name == SPEEDS:
            L.turbine, L.slip, L.engine = s["TurbineSpeed"], s["ClutchBSlip"], s["EngineSpeed"]
            L.speeds_step = L.sim_step
            L.speeds_rx_ts = frame.timestamp
        elif d.name == POWERTRAIN:
            L.output_speed, L.throttle, L.engine_torque = s["OutputSpeed"], s["ThrottlePos"], s["EngineTorque"]
        elif d.name == TRUTH:
            L.pressure_b, L.truth_s = s["PressureB"], now_s
            self._truth_timed_out = False
        elif d.name == TIME:
            L.sim_step = int(round(s["SimTime"] / SAMPLE_S))
        return d.name

    def _truth_missing(self, now_s: float) -> bool:
        base = self.latest.truth_s if self.latest.truth_s is not None else self.start_s
        missing = base is None or now_s - base > self.truth_timeout_s + 1e-9
        if missing and not self._truth_timed_out and base is not None:
            self.truth_timeouts += 1
            self.side.counters.timeouts[TRUTH] = self.truth_timeouts
        self._truth_timed_out = missing
        return missing

    def faults(self, now_s: float) -> dict:
        return {"speed_timeout": self.side.timed_out(SPEEDS, now_s),
                "powertrain_timeout": self.side.timed_out(POWERTRAIN, now_s),
                "truth_timeout": self._truth_missing(now_s) if self.kind is ControllerKind.SF else False}

    def inputs(self, t_s: float, now_s: float) -> TcuInputs:
        """TcuInputs for the logic at sample time t_s (receive clock now_s for timeouts)."""
        f = self.faults(now_s)
        L = self.latest
        valid = not (f["speed_timeout"] or f["powertrain_timeout"] or f["truth_timeout"])
        return TcuInputs(t_s=t_s, turbine_speed_rad_s=L.turbine, clutch_b_slip_rad_s=L.slip,
                         engine_speed_rad_s=L.engine, output_speed_rad_s=L.output_speed,
                         throttle_pct=L.throttle, engine_torque_nm=L.engine_torque,
                         pressure_b_kpa=L.pressure_b if L.pressure_b is not None else
                         (0.0 if self.kind is ControllerKind.SF else None),
                         speeds_valid=valid)

    def command_frame(self, valve_a_a: float, valve_b_a: float) -> can.Message:
        return self.side._frame(VALVE_CMD, {"ValveA_Current": valve_a_a, "ValveB_Current": valve_b_a})

    def output_frames(self, out: TcuOutputs, tick: int, now_s: float, *, loop_overruns: int = 0,
                      loop_time_max_us: float = 0.0) -> list[can.Message]:
        """TCU_ValveCmd and TCU_Debug every tick, TCU_Status every 10th (tick % 10 == 0)."""
        frames = [self.command_frame(out.valve_a_current_a, out.valve_b_current_a),
                  self.side._frame(DEBUG, {
                      "SlipRef": out.slip_ref_rad_s, "SlipError": out.slip_error_rad_s,
                      "PressureB_Est": out.pressure_b_est_kpa, "PressureB_Des": out.pressure_b_des_kpa,
                      "IntegralState": out.integral_state})]
        if tick % STATUS_PERIOD_TICKS == 0:
            frames.append(self.side._frame(STATUS, self.status_signals(out, now_s, loop_overruns, loop_time_max_us)))
        return frames

    def status_signals(self, out: TcuOutputs, now_s: float, loop_overruns: int = 0,
                       loop_time_max_us: float = 0.0) -> dict:
        f = self.faults(now_s)
        e2e = self.side.e2e_since_status
        saturated = out.shift_phase is ShiftPhase.INERTIA and (
            out.valve_b_current_a >= self.valve_max_a - 1e-9 or out.valve_b_current_a <= self.valve_min_a + 1e-9)
        sig = {
            "CurrentGear": out.current_gear, "TargetGear": out.target_gear,
            "ShiftPhase": phase_choice(out.shift_phase), "Controller": self.kind.name.lower(),
            "Fault_SpeedTimeout": int(f["speed_timeout"] or f["truth_timeout"]),
            "Fault_SpeedE2E": int(e2e[SPEEDS]),
            "Fault_PowertrainTimeout": int(f["powertrain_timeout"]),
            "Fault_PowertrainE2E": int(e2e[POWERTRAIN]),
            "Fault_ShiftAborted": int(out.shift_aborted),
            "ShiftInhibit": int(out.shift_inhibit or out.shift_phase is ShiftPhase.ABORT_RETURN),
            "ValveSaturated": int(saturated),
            "LoopOverruns": min(int(loop_overruns), 65535),
            "LoopTimeMax": min(max(float(loop_time_max_us), 0.0), 65535.0),
        }
        e2e.clear()
        return sig

    def report(self) -> dict:
        return self.side.report()


class PlantCanIO:
    """Plant receive path (TCU_ValveCmd -> ValveCommand, E2E, timeout -> de-energize) and send
    path (PlantOutputs -> PLANT_Time, PLANT_Powertrain every 10th step, PLANT_Truth, PLANT_Speeds,
    in that order: PLANT_Speeds last, so a receiver holding it has the rest of the step)."""

    def __init__(self, *, timeout_periods: int = 3, start_s: float | None = None,
                 codec: Codec | None = None) -> None:
        self.side = _Side(codec, timeout_periods, start_s)
        self.latest: ValveCommand | None = None
        self.last_rx_ts: float | None = None

    @property
    def counters(self) -> FrameCounters:
        return self.side.counters

    def receive(self, frame: can.Message, now_s: float) -> ValveCommand | None:
        """Take one received frame; return the ValveCommand if it is a valid TCU_ValveCmd."""
        d = self.side._decode(frame, now_s)
        if d is None or d.name != VALVE_CMD:
            return None
        cmd = ValveCommand(d.signals["ValveA_Current"], d.signals["ValveB_Current"])
        self.latest = cmd
        self.last_rx_ts = frame.timestamp
        return cmd

    def timed_out(self, now_s: float) -> bool:
        return self.side.timed_out(VALVE_CMD, now_s)

    def command(self, now_s: float) -> tuple[ValveCommand, bool]:
        """(command to apply, de-energized): the latest valid command, or 0 A when timed out."""
        if self.latest is None or self.timed_out(now_s):
            return ValveCommand(0.0, 0.0), True
        return self.latest, False

    def frames(self, y: PlantOutputs, step: int, deenergized: bool) -> list[can.Message]:
        f = [self.side._frame(TIME, {"SimTime": step * SAMPLE_S, "VehicleSpeed": y.vehicle_speed_m_s})]
        if step % POWERTRAIN_PERIOD_STEPS == 0:
            f.append(self.side._frame(POWERTRAIN, {"EngineTorque": y.engine_torque_nm, "OutputSpeed": y.output_speed_rad_s,
                                                  "ThrottlePos": y.throttle_pct}))
        f.append(self.side._frame(TRUTH, {"PressureB": y.pressure_b_kpa, "PressureA": y.pressure_a_kpa,
                                          "OutputTorque": y.output_torque_nm, "VehicleAccel": y.vehicle_accel_m_s2,
                                          "ValvesDeenergized": int(deenergized)}))
        f.append(self.side._frame(SPEEDS, {"TurbineSpeed": y.turbine_speed_rad_s, "ClutchBSlip": y.clutch_b_slip_rad_s,
                                           "EngineSpeed": y.engine_speed_rad_s}))
        return f

    def report(self) -> dict:
        return self.side.report()
