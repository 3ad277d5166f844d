"""The plant's frames: TCU_ValveCmd -> the command it applies, its outputs -> PLANT_* frames,
through the node layer (dbc.node.io: receive by ID, E2E, plausibility, timeouts) and the
DBC only. No clock, no bus: receive time is passed in, frames are returned.

The plant uses TCU_ValveCmd, and in lockstep TCU_Debug (the TCU's last frame of a step
releases the plant's next). Command timed out (no valid frame for ``timeout_periods``
periods) -> valves de-energized (0 A), reported in PLANT_Truth.ValvesDeenergized.
"""
from __future__ import annotations

import can

from dbc.codec import Codec
from dbc.messages import DEBUG, POWERTRAIN, SAMPLE_S, SPEEDS, TIME, TRUTH, VALVE_CMD, period_ticks
from dbc.node.io import FrameCounters, NodeIO

from .core import Y
from .plant import PlantOutputs, ValveCommand

__all__ = ["PlantCanIO", "plant_receives", "POWERTRAIN_PERIOD_STEPS"]

POWERTRAIN_PERIOD_STEPS = period_ticks(POWERTRAIN)


def plant_receives(mode: str) -> tuple[str, ...]:
    """The messages the plant's bus lets through: the command; in lockstep also TCU_Debug,
    the TCU's step marker (counted by ID, never decoded)."""
    return (VALVE_CMD, DEBUG) if mode == "lockstep" else (VALVE_CMD,)


class PlantCanIO:
    """Plant receive path (TCU_ValveCmd -> command, E2E, timeout -> de-energize) and send
    path (outputs -> PLANT_Time, PLANT_Powertrain every 10th step, PLANT_Truth, PLANT_Speeds;
    the order is ``frames``')."""

    def __init__(self, *, timeout_periods: int = 3, start_s: float | None = None,
                 codec: Codec | None = None) -> None:
        self.io = NodeIO("PLANT", (VALVE_CMD,), timeout_periods=timeout_periods, start_s=start_s, codec=codec)
        self.latest: ValveCommand | None = None
        self.last_rx_ts: float | None = None
        self.debug_id = self.io.codec.frame_id(DEBUG)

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

    def timed_out(self, now_s: float) -> bool:
        return self.io.timed_out(VALVE_CMD, now_s)

    def command(self, now_s: float) -> tuple[ValveCommand, bool]:
        """(command to apply, de-energized): the latest valid command, or 0 A when timed out."""
        if self.latest is None or self.timed_out(now_s):
            return ValveCommand(0.0, 0.0), True
        return self.latest, False

    def frames(self, y, step: int, deenergized: bool, *, speeds_early: bool = False):
        """This step's frames from the outputs ``y`` (PlantOutputs, or the compiled model's
        output row, plant_emulator.core.OUTPUT_FIELDS), each encoded when it is taken.
        PLANT_Time first: receivers take the step of the speeds that follow from it.
        Lockstep: PLANT_Speeds last (the TCU steps on it, with the rest of the step in hand).
        ``speeds_early`` (realtime): PLANT_Speeds right after PLANT_Time, on the bus before
        the review frames are encoded (the TCU reads the latest at its tick). The outputs are
        read when the first frame is taken: the rest may be taken after the model stepped on."""
        if isinstance(y, PlantOutputs):
            y = [float(getattr(y, f)) for f in Y._fields]
        else:
            y = y.tolist()  # Python floats: cheaper to index and to encode than numpy scalars
        io = self.io
        speeds = {"TurbineSpeed": y[Y.turbine_speed_rad_s], "ClutchBSlip": y[Y.clutch_b_slip_rad_s],
                  "EngineSpeed": y[Y.engine_speed_rad_s]}
        yield io.frame(TIME, {"SimTime": step * SAMPLE_S, "VehicleSpeed": y[Y.vehicle_speed_m_s]})
        if speeds_early:
            yield io.frame(SPEEDS, speeds)
        if step % POWERTRAIN_PERIOD_STEPS == 0:
            yield io.frame(POWERTRAIN, {"EngineTorque": y[Y.engine_torque_nm], "OutputSpeed": y[Y.output_speed_rad_s],
                                        "ThrottlePos": y[Y.throttle_pct]})
        yield io.frame(TRUTH, {"PressureB": y[Y.pressure_b_kpa], "PressureA": y[Y.pressure_a_kpa],
                               "OutputTorque": y[Y.output_torque_nm], "VehicleAccel": y[Y.vehicle_accel_m_s2],
                               "ValvesDeenergized": int(deenergized)})
        if not speeds_early:
            yield io.frame(SPEEDS, speeds)

    def report(self) -> dict:
        return self.io.report()
