"""The node's state as the UDS server sees it: live DIDs, the freeze frame, the conditions of
the routine and the resets, and the monitors that drive the DTC memory. Reads the logic's
input and output rows (tcu.core.INPUT_FIELDS / OUTPUT_FIELDS) and the receive path's
counters; writes nothing."""
from __future__ import annotations

from dbc.messages import POWERTRAIN, SAMPLE_S, SPEEDS

from .. import core
from ..phases import ControllerKind, ShiftPhase
from .dids import SNAPSHOT_DIDS

_I, _O = core.I, core.O
_IDLE, _FAULT = int(ShiftPhase.IDLE), int(ShiftPhase.FAULT)
_NOT_SHIFTING = (_IDLE, _FAULT)
_ABORTS = (int(ShiftPhase.ABORT_RAMP), int(ShiftPhase.ABORT_RETURN))


def _inp(field: str) -> property:
    j = getattr(_I, field)
    return property(lambda self: float(self._inp[j]))


def _out(field: str, kind=float) -> property:
    j = getattr(_O, field)
    return property(lambda self: kind(self._out[j]))


class LiveData:
    """One property per live DID (named as the DID) and per condition; ``value(name)`` reads
    a DID's."""

    def __init__(self, node) -> None:
        self.node = node  # tcu.node.TcuNode
        self._inp, self._out = node.logic.inp[0], node.logic.out[0]

    turbine_speed = _inp("turbine_speed_rad_s")
    clutch_b_slip = _inp("clutch_b_slip_rad_s")
    output_speed = _inp("output_speed_rad_s")
    engine_speed = _inp("engine_speed_rad_s")
    throttle = _inp("throttle_pct")
    speeds_valid = property(lambda self: bool(self._inp[_I.speeds_valid]))
    current_gear = _out("current_gear", int)
    target_gear = _out("target_gear", int)
    shift_phase = _out("shift_phase", int)
    pressure_b_est = _out("pressure_b_est_kpa")
    integral_state = _out("integral_state")

    @property
    def sim_time(self) -> float:
        """The plant's time (its last PLANT_Time): the same across a restart of the TCU."""
        return max(self.node.io.latest.sim_step, 0) * SAMPLE_S

    @property
    def loop_overruns(self) -> int:
        return self.node.loop_overruns

    @property
    def controller_kind(self) -> int:
        return int(self.node.kind)

    def value(self, name: str):
        return getattr(self, name)

    def freeze_frame(self) -> dict:
        return {d.name: float(self.value(d.name)) for d in SNAPSHOT_DIDS}

    # conditions
    @property
    def phase_idle(self) -> bool:
        return self.shift_phase == _IDLE

    @property
    def not_shifting(self) -> bool:
        return self.shift_phase in _NOT_SHIFTING


class Monitors:
    """The tests behind the DTCs, evaluated every ``period`` steps (docs/diagnostics.md):
    timeouts as the receive path judges them, rejected frames since the last evaluation, the
    shift's outcome, and (sf only) the truth's timeout."""

    def __init__(self, node, memory, live: LiveData) -> None:
        self.node, self.memory, self.live = node, memory, live
        self._rejected = {SPEEDS: 0, POWERTRAIN: 0, "driver": 0}
        self._secoc_rejected = 0
        self._malformed = 0
        self._shift_judged = False

    def _rejected_since(self, name: str, key: str | None = None) -> bool:
        """Frames of ``name`` rejected since the last evaluation (counted apart under ``key``:
        the driver's demand may ride in PLANT_Powertrain, judged for both)."""
        c, key = self.node.io.counters, key or name
        n = c.e2e_rejected[name] + c.out_of_range[name]
        new, self._rejected[key] = n > self._rejected[key], n
        return new

    def evaluate(self, now_s: float) -> None:
        io, mem, ff = self.node.io, self.memory, self.live.freeze_frame
        nio = io.io
        mem.report("speeds_timeout", nio.timed_out(SPEEDS, now_s), ff)
        mal = nio.codec.malformed_frames
        bad_speeds = self._rejected_since(SPEEDS) | (mal > self._malformed)
        self._malformed = mal
        mem.report("speeds_invalid", bad_speeds, ff)
        mem.report("powertrain_timeout", nio.timed_out(POWERTRAIN, now_s), ff)
        mem.report("powertrain_invalid", self._rejected_since(POWERTRAIN), ff)
        if io.driver:  # a TCU on a bus with the driver's frame
            mem.report("driver_timeout", nio.timed_out(io.driver_msg, now_s), ff)
            mem.report("driver_invalid", self._rejected_since(io.driver_msg, "driver") | io.latest.driver_bad, ff)
        sec = sum(nio.counters.secoc_rejected.values())
        mem.report("secoc_failed", sec > self._secoc_rejected, ff)  # same reaction as E2E: dropped, recorded
        self._secoc_rejected = sec
        if self.node.kind is ControllerKind.SF:
            mem.report("truth_timeout", io.truth_timed_out, ff)
        live = self.live
        phase = live.shift_phase
        if phase in _ABORTS or live._out[_O.shift_aborted]:
            if not self._shift_judged:
                mem.report("shift_aborted", True, ff)
                self._shift_judged = True
        elif phase == _IDLE and live.current_gear == 2:
            if not self._shift_judged:
                mem.report("shift_aborted", False, ff)
                self._shift_judged = True
        elif phase != _IDLE:
            self._shift_judged = False  # a shift in progress: judged at its end
