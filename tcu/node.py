"""The TCU as a node on the bus, without the bus and without the clock: frames in, a step at
a given tick and receive time, frames out, one log row per step. The 1 ms process
(tcu.runner) and trace replay (hil_scripts.trace.replay) both run this, so a lockstep trace
replays to the very commands the process sent.

Lockstep (virtual time): one step per received PLANT_Speeds frame (valid or not), at
t = k ms with k counted here, E2E timeouts on that virtual clock. Where PLANT_Speeds is
secured (SecOC), a frame whose freshness bits are not those of step k is another step's (a
replay, or a withheld frame sent late) and marks no step. A step whose PLANT_Speeds
never came (a fault on the wire) is taken when the next step's SimTime arrives, on the
step boundary and without it (``lockstep_steps``). When that frame comes later after all
(held on the wire, then drained with the next), it is the newest sample until the next one
and makes no step of its own: it is told from the current step's by its place in the
sequence (SecOC: its freshness value; else its E2E alive counter, which the plant advances
once a step). Stepping on it would take the next step on the late sample, and every later
step on the sample before its own, for the rest of the run. In each step the bus profile's
step marker goes last (TCU_Debug in classic-1m; TCU_ValveCmd where TCU_Debug is
decimated): it releases the plant's next step, so every frame of a step is on the bus
before the next.

End of the run: ``after_shift_s`` after the shift completed (2nd gear, IDLE), or at
``max_duration_s``; that step sends nothing.
"""
from __future__ import annotations

from collections import Counter, deque
from typing import NamedTuple

import can
import numpy as np

from dbc.e2e import COUNTER_MODULO
from dbc.messages import SAMPLE_S, SPEEDS
from dbc.profiles import get_profile
from dbc.node.ticklog import TickLog, breakdown_us as _breakdown_us

from . import core
from .calibration import Calibration
from .tcu_frames import TcuCanIO
from .diag.diagnostics import Diagnostics
from .shift_schedule import ShiftSchedule
from .logic import TcuLogic
from .xcp.on_node import XcpOnNode
from .phases import ControllerKind, ShiftPhase

_O = core.O
# per step: sample time, the plant step of the speeds used (lockstep: the step itself), the
# command's send time (wall clock, for the sensor-to-command latency), outputs, the inputs
# that matter for review, where the tick's time went (receive + decode, logic, encode + send,
# logging), the idle-time work before it and how late it woke (realtime), and the age of the
# speeds used, the shift type running and the gear the schedule asks for
LOG_COLUMNS = ("t_s", "sample_step", "cmd_wall_s", "valve_a_current_a", "valve_b_current_a", "phase", "gear",
               "target_gear", "slip_ref_rad_s", "slip_error_rad_s", "pressure_b_est_kpa", "pressure_b_des_kpa",
               "integral_state", "speeds_valid", "in_slip_rad_s", "in_turbine_speed_rad_s",
               "rx_us", "logic_us", "tx_us", "log_us", "idle_us", "late_us", "codec_us", "secoc_us",
               "secoc_tick_us", "sample_age_s", "shift_type", "requested_gear")
_OUT_TO_LOG = np.array([(LOG_COLUMNS.index(c), getattr(_O, f)) for c, f in (
    ("valve_a_current_a", "valve_a_current_a"), ("valve_b_current_a", "valve_b_current_a"),
    ("phase", "shift_phase"), ("gear", "current_gear"), ("target_gear", "target_gear"),
    ("slip_ref_rad_s", "slip_ref_rad_s"), ("slip_error_rad_s", "slip_error_rad_s"),
    ("pressure_b_est_kpa", "pressure_b_est_kpa"), ("pressure_b_des_kpa", "pressure_b_des_kpa"),
    ("integral_state", "integral_state"), ("shift_type", "shift_type"), ("requested_gear", "requested_gear"))])
_LOG_J, _OUT_J = _OUT_TO_LOG[:, 0], _OUT_TO_LOG[:, 1]
COL = {c: j for j, c in enumerate(LOG_COLUMNS)}
# lockstep: diagnostic work items after each step (a frame sent, a request answered, ...)
DIAG_ITEMS_PER_STEP = 16
_IDLE = int(ShiftPhase.IDLE)


class PreparedCalibration(NamedTuple):
    """A calibration as the compiled logic reads it (TcuNode.prepare_calibration)."""
    constants: np.ndarray  # (1,) the constants record
    tx: np.ndarray  # (N_TABLES, L) breakpoints
    ty: np.ndarray  # (N_TABLES, L) values
    tn: np.ndarray  # (N_TABLES,) lengths


class TcuNode:
    def __init__(self, cal: Calibration, controller: ControllerKind | str, *, mode: str = "realtime",
                 timeout_periods: int = 3, max_duration_s: float = 12.0, after_shift_s: float = 0.6,
                 diagnostics: bool = False, nvm_path=None, diag_rng=None, profile=None,
                 secoc_key: bytes | None = None, xcp: bool = False, driver: bool = False,
                 schedule: ShiftSchedule | None = None) -> None:
        self.cal = cal
        self.schedule = schedule or core.default_schedule()
        self.profile = get_profile(profile)
        self.kind = ControllerKind.parse(controller) if isinstance(controller, str) else controller
        self.mode = mode
        self.logic = TcuLogic(cal, self.kind, schedule=self.schedule)
        start = 0.0 if mode == "lockstep" else None  # realtime: the clock starts at the first frame
        self.io = TcuCanIO(self.kind, timeout_periods=timeout_periods, start_s=start,
                           valve_max_a=cal.valve.current_max_a, valve_min_a=cal.valve.current_min_a,
                           db=self.profile.database(), secoc_key=secoc_key, driver=driver)
        self.n_max = int(round(max_duration_s / SAMPLE_S))
        self.n_after = None if after_shift_s < 0 else int(round(after_shift_s / SAMPLE_S))
        self.log = TickLog(LOG_COLUMNS, self.n_max + 2)
        self.done_at: int | None = None
        self.shift_completed = False
        self.end_reason = "running"
        self.k_next = 0  # lockstep: the next step
        self._missed = 0  # lockstep: steps taken without their PLANT_Speeds, whose frame may still come
        self._counter_offset = 0  # lockstep: the speeds of step j carry alive counter j + this (mod 16)
        self._sample_step = 0  # lockstep: the step of the speeds in use
        self._speeds_id = self.io.ids[SPEEDS]
        v = self.io.io.codec.secoc_verifiers.get(SPEEDS)  # where the freshness bits sit, if secured
        self._speeds_fv = None if v is None else (v.spec.payload_length, v.spec.freshness_tx_bits // 8)
        self._row = None
        self.loop_overruns = 0  # the runner's count, for the diagnostic DID
        self.calibration_changes: list[dict] = []
        # the UDS server (tcu.diag); None: no diagnostics (offline replay of a run without them)
        self.diag = Diagnostics(self, nvm_path=nvm_path, rng=diag_rng) if diagnostics else None
        # the XCP slave (tcu.xcp, docs/xcp.md); None: no XCP
        self.xcp = XcpOnNode(self) if xcp else None

    def power_on_frames(self) -> list[can.Message]:
        """The power-on command (brake A held, clutch B empty: the logic's initial state)."""
        return [self.io.command_frame(self.cal.shift.hold_a_current_a, 0.0)]

    def receive(self, frame: can.Message, now_s: float) -> str | None:
        if self.diag is not None and self.diag.feed(frame):
            return None
        if self.xcp is not None and self.xcp.feed(frame):
            return None
        return self.io.receive(frame, now_s)

    def lockstep_steps(self, frame: can.Message) -> range:
        """Lockstep: take one received frame; the steps it makes due (k, at now = k ms)."""
        k = self.k_next
        if self.diag is not None and self.diag.feed(frame):
            return range(0)
        if self.xcp is not None and self.xcp.feed(frame):
            return range(0)
        name = self.io.receive(frame, k * SAMPLE_S)
        if name == self.io.time_name and self.io.latest.sim_step > k:
            self._missed += self.io.latest.sim_step - k
            return range(k, self.io.latest.sim_step)  # the speeds of these steps never came
        if frame.arbitration_id == self._speeds_id and not frame.is_extended_id:
            if name == SPEEDS:  # valid: placed by its counter (SecOC: its freshness)
                return range(0) if self._place_sample(k) < k else range(k, k + 1)
            if self._another_steps(frame, k):
                return range(0)  # a rejected secured frame of another step (withheld, replayed)
            return range(k, k + 1)
        return range(0)

    def _another_steps(self, frame: can.Message, k: int) -> bool:
        """Whether a secured PLANT_Speeds carries another step's freshness bits (the plant's
        lockstep counts only the frame of its own step, docs/secoc.md)."""
        fv = self._speeds_fv
        if fv is None or len(frame.data) < fv[0] + fv[1]:
            return False
        return int.from_bytes(frame.data[fv[0]:fv[0] + fv[1]], "big") != k % (1 << 8 * fv[1])

    def _place_sample(self, k: int) -> int:
        """Lockstep: the step of the valid PLANT_Speeds just taken (k, or an earlier one taken
        without it). While no step went without its speeds, it is step k's: that sets the
        counter's offset. (Told apart for up to 15 steps of lateness: a frame that late comes
        after a timeout, and is taken for the current step's.)"""
        L = self.io.latest
        if self._missed == 0:
            self._counter_offset = (L.speeds_counter - k) % COUNTER_MODULO
            j = k
        elif L.speeds_fv is not None:  # SecOC: the authentic step
            j = L.speeds_step
        else:
            j = k - (k + self._counter_offset - L.speeds_counter) % COUNTER_MODULO
        self._missed = min(self._missed, k - 1 - j) if j < k else 0
        self._sample_step = j
        return j

    def compute(self, k: int, now_s: float, sample_age_s: float | None = None) -> bool:
        """The logic's step at t = k ms, timeouts judged at receive time now_s; logs the row.
        ``sample_age_s``: how much older than the step the speeds are (lockstep knows it
        from their step; else, unless given, counted from their first use). False when the
        run is over (the caller then sends nothing)."""
        lg = self.logic
        t = k * SAMPLE_S
        if self.mode == "lockstep":
            sample_age_s = (k - self._sample_step) * SAMPLE_S
        valid = self.io.fill_inputs(lg.inp[0], t, now_s, sample_age_s)
        o = lg.step_raw()[0]
        if self.diag is not None:  # the routine's valve override, the monitors, calibration writes
            self.diag.after_step(k, t, o)
        if self.xcp is not None:  # the DAQ event, a calibration from the pages between shifts
            self.xcp.after_step(k, o)
        r = self._row = self.log.next_row()
        r[0] = t
        r[1] = k if self.mode == "lockstep" else self.io.latest.speeds_step
        r[COL["sample_age_s"]] = lg.inp[0, core.I.sample_age_s]
        r[_LOG_J] = o[_OUT_J]
        r[13] = 1.0 if valid else 0.0
        r[14] = lg.inp[0, 2]
        r[15] = lg.inp[0, 1]
        self.k_next = k + 1
        if self.done_at is None and o[_O.current_gear] == 2 and o[_O.shift_phase] == _IDLE:
            self.done_at = k
            self.shift_completed = True
        if self.n_after is not None and self.done_at is not None and k - self.done_at >= self.n_after:
            self.end_reason = "shift completed"
            return False
        if k >= self.n_max:
            self.end_reason = "max duration"
            return False
        return True

    def frames(self, k: int, now_s: float, *, loop_overruns: int = 0, loop_time_max_us: float = 0.0):
        """This step's frames (compute() first), in the order to send them, each encoded when
        it is taken: the command first, so it is on the bus before the review frames are
        encoded. In lockstep the step marker goes last: it releases the plant's next step.
        In classic-1m that is TCU_Debug, not the command, so that a fault on TCU_ValveCmd
        does not stall the handshake; where TCU_Debug is decimated it is the command (and a
        command kept off the wire stalls the plant until its --lockstep-timeout)."""
        io, o = self.io, self.logic.out[0]
        debug, status = io.debug_due(k), io.status_due(k)
        lockstep = self.mode == "lockstep"
        if lockstep and self.profile.marker_is_command:
            if debug:
                yield io.debug_frame(o)
            if status:
                yield io.status_frame(o, now_s, loop_overruns, loop_time_max_us)
            yield io.command_frame(o[_O.valve_a_current_a], o[_O.valve_b_current_a])
            return
        yield io.command_frame(o[_O.valve_a_current_a], o[_O.valve_b_current_a])
        if debug and not lockstep:
            yield io.debug_frame(o)
        if status:
            yield io.status_frame(o, now_s, loop_overruns, loop_time_max_us)
        if debug and lockstep:
            yield io.debug_frame(o)

    def prepare_calibration(self, cal: Calibration, schedule: ShiftSchedule | None = None) -> PreparedCalibration:
        """What the compiled logic reads of ``cal`` and a shift schedule (default: the one in
        use): the constants (one record) and the lookup tables (the clutch's friction, the
        converter's, the shift lines), computed outside the tick."""
        schedule = schedule or self.schedule
        row = core.constants_records([core.constants(cal, self.kind, schedule)])
        return PreparedCalibration(row, *core.table_rows(cal, schedule, self.logic.arrays.tx.shape[-1]))

    def set_calibration(self, cal: Calibration, prepared: PreparedCalibration | None = None,
                        source: str = "diagnostics", schedule: ShiftSchedule | None = None) -> None:
        """Use ``cal`` (and ``schedule``, default: the one in use) from the next step
        (``prepared`` by prepare_calibration from both, or here): the constants and the
        tables, so that a curve written over XCP or a shift line written over UDS reaches the
        logic too. The diagnostics call this between shifts only."""
        schedule = schedule or self.schedule
        p = prepared if prepared is not None else self.prepare_calibration(cal, schedule)
        a = self.logic.arrays
        a.c[0], a.tx[0], a.ty[0], a.tn[0] = p.constants[0], p.tx, p.ty, p.tn
        self.cal, self.schedule = cal, schedule
        self.calibration_changes.append({"at_step": self.k_next, "source": source})

    def power_on_logic(self, cal: Calibration, schedule: ShiftSchedule | None = None) -> None:
        """The logic as at power-on (a hard ECUReset): 1st gear, idle, the power-on calibration
        (and shift schedule)."""
        self.set_calibration(cal, schedule=schedule)
        a = self.logic.arrays
        core.power_on(a.c, a.s, a.uh, a.sh, 0)

    def diag_work(self, send, now_s: float) -> int:
        """One item of diagnostic work (idle time), XCP's first; 0 when there is none."""
        if self.xcp is not None and self.xcp.work(send, now_s):
            return 1
        return 0 if self.diag is None else self.diag.work(send, now_s)

    def diag_work_after_step(self, send, budget: int = DIAG_ITEMS_PER_STEP) -> None:
        """Lockstep (the process and replay): the diagnostic work after a step, bounded as the
        idle time bounds it in realtime."""
        for _ in range(budget):
            if not self.diag_work(send, self.k_next * SAMPLE_S):
                return

    def note(self, column: str, value: float) -> None:
        """Put a figure of this step into its log row (timings, the command's send time)."""
        if self._row is not None:
            self._row[COL[column]] = value

    def step(self, k: int, now_s: float, **kw) -> list[can.Message] | None:
        """compute() and frames() together; None when the run is over."""
        if not self.compute(k, now_s):
            return None
        return list(self.frames(k, now_s, **kw))

    def report(self) -> dict:
        return {"frames": self.io.report(), "shift_completed": self.shift_completed,
                "end_reason": self.end_reason, "controller": self.kind.label,
                "calibration": self.cal.source, "log_rows_lost": self.log.lost,
                **({"diagnostics": self.diag.report()} if self.diag is not None else {}),
                **({"xcp": self.xcp.report()} if self.xcp is not None else {})}


class SampleAge:
    """Realtime: how many steps older than the tick the speeds in use are, from their plant
    step (PLANT_Time). Ticks and plant steps are both 1 ms deadlines on one clock, phase-locked
    (tcu.runner), so tick k's own sample is step k + c, c the most frequent step - k of the
    last ``window`` ticks: a late sample lowers step - k for a tick or two, a late tick raises
    it, neither moves c."""

    def __init__(self, window: int = 64) -> None:
        self.window = window
        self._seen: deque = deque()
        self._counts: Counter = Counter()

    def __call__(self, k: int, step: int) -> int:
        d = step - k
        self._seen.append(d)
        self._counts[d] += 1
        if len(self._seen) > self.window:
            old = self._seen.popleft()
            self._counts[old] -= 1
            if not self._counts[old]:
                del self._counts[old]
        c = max(self._counts, key=self._counts.__getitem__)
        return max(0, c - d)


def breakdown_us(log: TickLog) -> dict:
    """Where the ticks' time went (see dbc.node.ticklog.breakdown_us)."""
    return _breakdown_us(log, ("rx", "logic", "tx", "log"), within=("codec", "secoc", "secoc_tick"))

