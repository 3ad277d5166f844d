"""The plant's frames: TCU_ValveCmd -> the command it applies, its outputs -> PLANT_* frames and
the driver's DRIVER_Demand (the plant process is the rest of the vehicle, its driver included),
through the node layer (dbc.node.frame_io: receive by ID, E2E, plausibility, timeouts) and the
DBC only. No clock, no bus: receive time is passed in, frames are returned.

The plant uses TCU_ValveCmd, and in lockstep the bus profile's step marker (the TCU's last
frame of a step releases the plant's next: TCU_Debug, or TCU_ValveCmd where TCU_Debug is
decimated). Command timed out (no valid frame for ``timeout_periods`` periods) -> valves
de-energized (0 A), reported in PLANT_Truth.ValvesDeenergized.

The message set is the bus profile's: what is sent each step follows the DBC's periods, and
the signals go to whichever message carries them (SimTime and VehicleSpeed: PLANT_Time, or
PLANT_Truth in fd-secoc). With SecOC the plant's frames carry its step as freshness value
(``epoch << 24 | step``, dbc.secoc), and it expects the command's near its own step.
"""
from __future__ import annotations

import can

from dbc.codec import Codec
from dbc.messages import DEBUG, DRIVER, POWERTRAIN, SAMPLE_S, SPEEDS, TIME, TRUTH, VALVE_CMD, carrier, period_ticks
from dbc.node.frame_io import FrameCounters, NodeIO
from dbc.secoc import EPOCH_SHIFT, STEP_MASK

from .core import Y
from .plant import PlantOutputs, ValveCommand

__all__ = ["PlantCanIO", "plant_receives"]


def plant_receives(mode: str, marker: str = DEBUG) -> tuple[str, ...]:
    """The messages the plant's bus lets through: the command; in lockstep also the TCU's
    step marker (TCU_Debug: counted by ID, never decoded; or the command itself)."""
    return tuple(dict.fromkeys((VALVE_CMD, marker))) if mode == "lockstep" else (VALVE_CMD,)


class PlantCanIO:
    """Plant receive path (TCU_ValveCmd -> command, E2E, timeout -> de-energize) and send
    path (outputs -> PLANT_Time, PLANT_Powertrain and DRIVER_Demand every 10th step, PLANT_Truth,
    PLANT_Speeds; the order is ``frames``'). ``driver``: the plant is the driver node too and sends
    DRIVER_Demand (off: the bus of before that frame, where the TCU takes ThrottlePos as the pedal)."""

    def __init__(self, *, timeout_periods: int = 3, start_s: float | None = None,
                 codec: Codec | None = None, db=None, secoc_key: bytes | None = None,
                 secoc_epoch: int = 0, driver: bool = False) -> None:
        codec = codec or Codec(db, timeout_periods=timeout_periods, start_s=start_s, secoc_key=secoc_key)
        db = codec.db
        self.io = NodeIO("PLANT", (VALVE_CMD,), timeout_periods=timeout_periods, start_s=start_s, codec=codec)
        self.latest: ValveCommand | None = None
        self.last_rx_ts: float | None = None
        if not 0 <= secoc_epoch < 256:
            raise ValueError(f"SecOC epoch: expected 0..255, got {secoc_epoch}")
        self.epoch_base = secoc_epoch << EPOCH_SHIFT
        self.cmd_verifier = codec.secoc_verifiers.get(VALVE_CMD)
        # what goes out each step, in order: (message, period in steps, signals, secured)
        self._plan = {}
        # (where a profile carries the driver's signals in PLANT_Powertrain they go out with it,
        # their values the same either way)
        for name in (TIME, SPEEDS, POWERTRAIN) + ((DRIVER,) if driver else ()) + (TRUTH,):
            if codec.has(name):
                m = codec.message(name)
                sigs = tuple(sg.name for sg in m.signals if not sg.name.startswith(name + "_"))
                self._plan[name] = (period_ticks(name, db), sigs, codec.secured(name))
        first = carrier("SimTime", db)  # SimTime first in lockstep: the recorder stamps by it
        self._order = {True: tuple(dict.fromkeys((TIME, SPEEDS, POWERTRAIN, DRIVER, TRUTH))),
                       False: tuple(dict.fromkeys((first, POWERTRAIN, DRIVER, TRUTH, SPEEDS)))}

    @property
    def counters(self) -> FrameCounters:
        return self.io.counters

    def receive(self, frame: can.Message, now_s: float) -> ValveCommand | None:
        """Take one received frame; return the command if it is a valid TCU_ValveCmd."""
        d = self.io.receive(frame, now_s)
        if d is None or d.name != VALVE_CMD:
            return None
        cmd = ValveCommand(d.signals["ValveA_Current"], d.signals["ValveB_Current"])
        self.latest = cmd
        self.last_rx_ts = frame.timestamp
        return cmd

    def expect_step(self, step: int) -> None:
        """SecOC: the plant is at `step`; commands are expected with freshness near it."""
        if self.cmd_verifier is not None:
            self.cmd_verifier.expect = self.epoch_base | (step & STEP_MASK)

    def timed_out(self, now_s: float) -> bool:
        return self.io.timed_out(VALVE_CMD, now_s)

    def command(self, now_s: float) -> tuple[ValveCommand, bool]:
        """(command to apply, de-energized): the latest valid command, or 0 A when timed out."""
        if self.latest is None or self.timed_out(now_s):
            return ValveCommand(0.0, 0.0), True
        return self.latest, False

    def frames(self, y, step: int, deenergized: bool, *, speeds_early: bool = False):
        """This step's frames from the outputs ``y`` (PlantOutputs, or the compiled model's
        output row, plant_emulator.core.OUTPUT_FIELDS), each encoded when it is taken, in the
        order PLANT_Time, PLANT_Powertrain, DRIVER_Demand, PLANT_Truth, PLANT_Speeds, each when its DBC
        period makes it due. SimTime goes first where it has a frame of its own: receivers
        take the step of the speeds that follow from it. Lockstep: PLANT_Speeds last (the TCU
        steps on it, with the rest of the step in hand). ``speeds_early`` (realtime):
        PLANT_Speeds right after PLANT_Time, on the bus before the review frames are encoded
        (the TCU reads the latest at its tick). The outputs are read when the first frame is
        taken: the rest may be taken after the model stepped on."""
        if isinstance(y, PlantOutputs):
            y = [float(getattr(y, f)) for f in Y._fields]
        else:
            y = y.tolist()  # Python floats: cheaper to index and to encode than numpy scalars
        values = {"SimTime": step * SAMPLE_S, "VehicleSpeed": y[Y.vehicle_speed_m_s],
                  "TurbineSpeed": y[Y.turbine_speed_rad_s], "ClutchBSlip": y[Y.clutch_b_slip_rad_s],
                  "EngineSpeed": y[Y.engine_speed_rad_s], "EngineTorque": y[Y.engine_torque_nm],
                  "OutputSpeed": y[Y.output_speed_rad_s], "ThrottlePos": y[Y.throttle_pct],
                  "PressureB": y[Y.pressure_b_kpa], "PressureA": y[Y.pressure_a_kpa],
                  "OutputTorque": y[Y.output_torque_nm], "VehicleAccel": y[Y.vehicle_accel_m_s2],
                  "ValvesDeenergized": int(deenergized), "CommandSecOCFailed": 0,
                  "AccelPedal": y[Y.pedal_pct], "BrakePressure": y[Y.brake_pressure_bar],
                  "Selector": int(y[Y.selector])}
        order = self._order[speeds_early]
        fv = self.epoch_base | (step & STEP_MASK)
        io, plan = self.io, self._plan
        for name in order:
            p = plan.get(name)
            if p is None or step % p[0]:
                continue
            if name == TRUTH:  # a rejected command since the last PLANT_Truth (dbc.node.frame_io's flag)
                values["CommandSecOCFailed"] = int(io.secoc_since_status.pop(VALVE_CMD, False))
            yield io.frame(name, {k: values[k] for k in p[1]}, fv if p[2] else None)

    def report(self) -> dict:
        return self.io.report()
