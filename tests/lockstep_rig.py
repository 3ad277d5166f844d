"""An in-process lockstep run: the TCU node (tcu.node.TcuNode) and the plant's side of the
handshake (plant_emulator.lockstep.LockstepPlant), the very code the two lockstep processes
run, connected by two frame queues in one thread, on virtual time (no bus, no clock, no
sleep). A wire fault holds back or drops the frames of one message in a window, as
`tcu-hil run --fault delay:MSG:Dms@T+W` / `drop:MSG:1@T+W` do on the sender's bus
(docs/faults.md): held frames go out FIFO when a later frame of the message is sent at or
after their due time, and all at once at the window's end; the window is judged on the
sender's SimTime (the plant: the PLANT_Time it sent last; the TCU: the one it received
last); faults on one message must not overlap in time (the fault bus would apply the later
one to frames the earlier one lets go). tests/test_late_frame.py checks this rig against
`tcu-hil run`.

A run can be copied between two plant steps (``fork``, with other faults from there on),
and two runs compared (``same_state``): once a disturbed run's state is bit for bit the
undisturbed run's at the same step, both go on as one (everything here is deterministic).
"""
from __future__ import annotations

import copy
import types
from collections import deque
from dataclasses import dataclass, field

import can
import numpy as np

from dbc.messages import DRIVER, SAMPLE_S, SPEEDS, VALVE_CMD
from dbc.node.ticklog import TickLog
from plant_emulator.plant_frames import PlantCanIO
from plant_emulator.core import Y
from plant_emulator.lockstep import LockstepPlant
from plant_emulator.plant import Plant
from plant_emulator.scenario import load_scenario
from tcu.calibration import load_calibration
from tcu.node import TcuNode
from tcu.phases import ShiftPhase

SENDER = {SPEEDS: "PLANT", VALVE_CMD: "TCU", DRIVER: "PLANT"}
INERTIA = int(ShiftPhase.INERTIA)


@dataclass(frozen=True)
class WireFault:
    message: str  # PLANT_Speeds, TCU_ValveCmd or DRIVER_Demand
    at_s: float
    window_s: float = 0.001
    delay_s: float | None = None  # None: the frames in the window are dropped

    def spec(self) -> str:
        """The same fault for `tcu-hil run --fault`."""
        win = f"@{self.at_s * 1e3:.0f}ms+{self.window_s * 1e3:.0f}ms"
        if self.delay_s is None:
            return f"drop:{self.message}:1{win}"
        return f"delay:{self.message}:{self.delay_s * 1e3:.0f}ms{win}"

    def active(self, t: float | None) -> bool:
        return t is not None and self.at_s - 1e-9 <= t < self.at_s + self.window_s - 1e-9

    @property
    def last_step(self) -> int:
        """The last step whose frame the fault touches."""
        return round((self.at_s + self.window_s) / SAMPLE_S) - 1


@dataclass
class Wire:
    """One node's sends onto the other's queue, through that node's wire faults."""
    out: deque
    faults: list = field(default_factory=list)  # (WireFault, arbitration ID, held: deque of (due, frame))

    def send(self, frame: can.Message, t: float | None) -> bool:
        """Put ``frame`` through the faults onto the other node's queue; whether it went out."""
        frames = [frame]
        for f, fid, held in self.faults:
            if frame.arbitration_id != fid:
                continue
            if not f.active(t):
                frames = [h for _, h in held] + frames  # the window is over: the queue drains at once
                held.clear()
                continue
            if f.delay_s is not None:
                while held and held[0][0] <= t + 1e-9:
                    frames.insert(-1, held.popleft()[1])
                held.append((t + f.delay_s, frame))
            frames.pop()  # held back or dropped
        self.out.extend(frames)
        return bool(frames) and frames[-1] is frame


class Rig:
    def __init__(self, scenario: str = "nominal", controller: str = "ofb-int", *, cal=None,
                 max_duration_s: float = 12.0, after_shift_s: float = 0.6, plant: Plant | None = None,
                 driver: bool = False) -> None:
        """``plant``: another plant than the scenario's (a scripted manoeuvre); ``driver``: the
        plant sends DRIVER_Demand and the TCU takes the driver's demand from it."""
        self.tcu = TcuNode(cal or load_calibration(), controller, mode="lockstep", max_duration_s=max_duration_s,
                           after_shift_s=after_shift_s, driver=driver)
        self.pio = PlantCanIO(driver=driver)
        codec = self.pio.io.codec
        self.ids = {n: codec.frame_id(n) for n in (SPEEDS, VALVE_CMD) + ((DRIVER,) if driver else ())}
        self.to_tcu, self.to_plant = deque(), deque()
        self.wires = {"PLANT": Wire(self.to_tcu), "TCU": Wire(self.to_plant)}
        self.speeds_went_out = True
        n = self.tcu.n_max + 2
        self.slip = np.full(n, np.nan)  # the plant's slip of each step
        self.speeds_counter = np.full(n, -1)  # the alive counter of the speeds each TCU step used
        self.cmd_counter = np.full(n, -1)  # the counter of the latest valid command as of each TCU step
        self._cmd = 0  # the power-on command's counter
        self.ls = LockstepPlant(plant if plant is not None else Plant(load_scenario(scenario)), self.pio, send=self._plant_send,
                                speeds_went_out=self._speeds_went_out, log=self._plant_log, n_max=n - 1,
                                marker_id=codec.frame_id(self.tcu.profile.step_marker))
        for f in self.tcu.power_on_frames():
            self.wires["TCU"].send(f, None)
        cmd = None
        while cmd is None:
            cmd = self.pio.receive(self.to_plant.popleft(), 0.0)
        self.need = self.ls.start(cmd)
        self.done = False
        self.log_from = 0  # the TCU step of the log's first row (a forked run's log starts at the fork)

    # --- the two nodes' ends of the wire ---
    def _plant_log(self, k, applied, deen) -> None:
        self.slip[k] = self.ls.plant.y[Y.clutch_b_slip_rad_s]

    def _plant_send(self, frame) -> None:
        went = self.wires["PLANT"].send(frame, self.ls.k * SAMPLE_S)
        if frame.arbitration_id == self.ids[SPEEDS]:
            self.speeds_went_out = went

    def _speeds_went_out(self) -> bool:
        return self.speeds_went_out

    def _tcu_send(self, frame) -> None:
        st = self.tcu.io.latest.sim_step
        self.wires["TCU"].send(frame, st * SAMPLE_S if st >= 0 else None)

    def _plant_take(self, frame) -> None:
        ls, m = self.ls, self.ls.markers
        latest = ls.latest
        ls.take(frame)
        if frame.arbitration_id == self.ids[VALVE_CMD] and ls.latest is not latest:
            self._cmd = frame.data[1] & 0x0F
        if ls.markers > m:
            self.cmd_counter[m] = self._cmd

    # --- running ---
    def add_fault(self, fault: WireFault) -> None:
        self.wires[SENDER[fault.message]].faults.append((fault, self.ids[fault.message], deque()))

    def advance(self) -> bool:
        """Until the plant has published its next step; False when the run ended."""
        tcu, ls = self.tcu, self.ls
        k0 = ls.k
        while ls.k == k0:
            while self.to_tcu:
                for k in tcu.lockstep_steps(self.to_tcu.popleft()):
                    if not tcu.compute(k, k * SAMPLE_S):
                        self.done = True
                        return False
                    self.speeds_counter[k] = tcu.io.latest.speeds_counter
                    for g in tcu.frames(k, k * SAMPLE_S):
                        self._tcu_send(g)
            while ls.markers < self.need:
                if not self.to_plant:
                    raise AssertionError(f"lockstep stalled: the plant waits for TCU step {self.need - 1} "
                                         f"at step {ls.k}")
                self._plant_take(self.to_plant.popleft())
            self.need = ls.go_on()
        return True

    def run(self, until_s: float | None = None) -> "Rig":
        while (until_s is None or self.ls.k * SAMPLE_S < until_s - 1e-9) and self.advance():
            pass
        return self

    @property
    def step(self) -> int:
        return self.ls.k

    def fork(self, *faults: WireFault) -> "Rig":
        """A copy of this run from here on, with ``faults`` added; the cantools databases are
        shared (read only), the TCU log of the copy starts empty (``log_from``)."""
        memo = {id(self.tcu.io.io.codec.db): self.tcu.io.io.codec.db, id(self.pio.io.codec.db): self.pio.io.codec.db,
                id(self.tcu.log): _GrowingLog(self.tcu.log.columns, 256)}
        for codec in (self.tcu.io.io.codec, self.pio.io.codec):
            for spec in codec._specs.values():
                memo[id(spec)] = spec
        twin = copy.deepcopy(self, memo)
        twin.log_from = self.tcu.log.n
        for f in faults:
            twin.add_fault(f)
        return twin

    def rows(self, name: str) -> np.ndarray:
        return self.tcu.log.column(name)

    @property
    def quiet(self) -> bool:
        """No frame held back on the wire and none in flight."""
        return not any(h for w in self.wires.values() for _, _, h in w.faults)


class _GrowingLog(TickLog):
    """A forked run's TCU log: small at first (TickLog(columns, 256)), it grows as rows come."""

    def next_row(self):
        if self.n == self.data.shape[0]:
            self.data = np.concatenate([self.data, np.full_like(self.data, np.nan)])
        return super().next_row()


# attributes that count or record, and never change what a node does next
_RECORDS = frozenset((
    "counters", "_counts", "timeouts_at_s", "own_echoes", "ignored", "e2e_since_status", "secoc_since_status",
    "_extra_timeouts", "unknown_frames", "malformed_frames", "clipped_values", "clipped_by_signal", "spent_ns",
    "log", "log_from", "truth_timeouts", "calibration_changes", "slip", "speeds_counter", "cmd_counter", "faults",
    "wires", "_row", "loop_overruns", "_cmd"))


def same_run(a: Rig, b: Rig) -> bool:
    """Whether runs a and b are in the same state (same_state), looking first where a
    disturbance lasts longest: the plant's and the logic's state."""
    for x, y in ((a.ls.plant.arrays.s, b.ls.plant.arrays.s), (a.tcu.logic.arrays.s, b.tcu.logic.arrays.s)):
        if x.tobytes() != y.tobytes():
            return False
    return a.step == b.step and a.quiet and b.quiet and same_state(a, b) is None


def same_state(a, b, _seen=None, path="rig") -> str | None:
    """None when runs a and b (a copy of a, or of the same start) are in the same state, bit
    for bit, apart from what only counts or records (_RECORDS); else the path of the first
    difference."""
    seen = _seen if _seen is not None else set()
    if id(a) in seen or a is b:
        return None
    seen.add(id(a))
    if type(a) is not type(b):
        return path
    if isinstance(a, np.ndarray):
        return None if a.shape == b.shape and a.tobytes() == b.tobytes() else path
    if isinstance(a, (int, float, str, bytes, bytearray, bool, type(None))):
        return None if a == b or (a != a and b != b) else path
    if isinstance(a, (list, tuple, deque)):
        if len(a) != len(b):
            return path
        for i, (x, y) in enumerate(zip(a, b)):
            if (d := same_state(x, y, seen, f"{path}[{i}]")) is not None:
                return d
        return None
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return path
        for key in a:
            if key not in _RECORDS and (d := same_state(a[key], b[key], seen, f"{path}.{key}")) is not None:
                return d
        return None
    if isinstance(a, (types.MethodType, types.FunctionType)) or type(a).__module__.startswith("cantools"):
        return None  # bound methods (the rig's own), the DBC
    if isinstance(a, can.Message):
        return None if (a.arbitration_id, bytes(a.data), a.is_extended_id) == \
            (b.arbitration_id, bytes(b.data), b.is_extended_id) else path
    attrs = getattr(a, "__dict__", None)
    if attrs is None:
        slots = [s for c in type(a).__mro__ for s in getattr(c, "__slots__", ())]
        attrs, other = {s: getattr(a, s) for s in slots}, {s: getattr(b, s) for s in slots}
    else:
        other = b.__dict__
    return same_state(attrs, other, seen, path)


def max_slip_error(k, phase, slip_ref, slip, from_row: int = 0) -> float:
    """The summary's max |slip error|: max |ClutchBSlip - SlipRef| over the first inertia
    phase (hil_scripts.results.metrics) from TCU row ``from_row`` on, from the TCU's rows (the
    step of the sample each used, its phase and reference) and the plant's slip per step."""
    i = np.flatnonzero(phase[from_row:] == INERTIA) + from_row
    i0 = i[0]
    after = np.flatnonzero(phase[i0:] != INERTIA)
    i1 = i0 + after[0] if len(after) else len(phase)
    return float(np.max(np.abs(slip[k[i0:i1].astype(int)] - slip_ref[i0:i1])))


def run_max_slip_error(rig: Rig, from_row: int = 0) -> float:
    return max_slip_error(rig.rows("sample_step"), rig.rows("phase"), rig.rows("slip_ref_rad_s"), rig.slip,
                          from_row)


@dataclass
class WalkPoint:
    kind: str
    fault: WireFault
    fork_step: int  # the TCU step of the run's first own row
    converged_at: int | None  # the step from which the run was the undisturbed one's, bit for bit
    late_samples: list  # TCU steps from the fault's last step + 2 on that did not use their own sample
    late_commands: list  # ... and TCU steps whose command the plant did not have by the next
    rows: tuple  # the run's own TCU rows (sample step, phase, reference), from its fork
    slip: np.ndarray  # the plant's slip per step (NaN before the fork)
    max_error_rad_s: float = float("nan")  # spliced from the undisturbed run's where they meet

    def splice(self, base: Rig, from_row: int = 0) -> None:
        n0, n = self.fork_step, len(self.rows[0])
        end = n if self.converged_at is None else self.converged_at - n0
        cols = [np.concatenate([base.rows(c)[:n0], mine[:end]] +
                               ([base.rows(c)[n0 + end:]] if self.converged_at is not None else []))
                for c, mine in zip(("sample_step", "phase", "slip_ref_rad_s"), self.rows)]
        slip = base.slip.copy()
        mine = np.isfinite(self.slip)
        if self.converged_at is not None:
            mine[self.converged_at:] = False
        slip[mine] = self.slip[mine]
        self.max_error_rad_s = max_slip_error(*cols, slip, from_row)


def _inertia_over(tw: Rig, base_had_inertia: bool) -> bool:
    """The run's inertia phase is over: its max |slip error| is known."""
    ph = tw.rows("phase")
    return len(ph) > 0 and ph[-1] != INERTIA and (base_had_inertia or bool((ph == INERTIA).any()))


def _off_timing(f: WireFault, tw: Rig) -> tuple[list, list]:
    """From two steps after the fault's last one: the TCU steps that did not use the plant's
    sample of their own step (the plant sends step k's with alive counter k mod 16), and the
    TCU steps whose command the plant did not have by the TCU's next step (step k's command
    has counter k + 1: the power-on command had 0)."""
    k = np.arange(max(tw.log_from, f.last_step + 2), tw.log_from + tw.tcu.log.n - 1)  # the last row may be the end
    m = np.arange(f.last_step + 2, tw.step - 1)
    m = m[tw.cmd_counter[m] >= 0]
    return list(k[tw.speeds_counter[k] != k % 16]), list(m[tw.cmd_counter[m] != (m + 1) % 16])


@dataclass
class _Run:
    kind: str
    fault: WireFault
    rig: Rig
    merged: list = field(default_factory=list)  # (kind, fault, off timing) of runs that became this one


def _same_rows(a: Rig, b: Rig) -> bool:
    return a.tcu.log.n == b.tcu.log.n and all(
        x.tobytes() == y.tobytes() for x, y in ((a.tcu.log.data[:a.tcu.log.n], b.tcu.log.data[:b.tcu.log.n]),
                                                (a.slip, b.slip), (a.speeds_counter, b.speeds_counter),
                                                (a.cmd_counter, b.cmd_counter)))


def walk(scenario: str, kinds: dict, at_steps, cal=None, *, make=None, from_row: int = 0
         ) -> tuple[Rig, list[WalkPoint]]:
    """The undisturbed run of ``scenario`` (or of ``make()``, a new Rig) and one run per fault
    kind and step of ``at_steps`` (kinds: name -> (message, window_s, delay_s or None)); the
    max slip error is that of the first inertia phase from TCU row ``from_row`` on. Each disturbed run is forked from
    the undisturbed one the step before its fault and goes on beside it until it is back in
    its state (from there on it is the undisturbed run), until its own inertia phase is over
    (its max error is known then), or until its end. Two runs of one fault step that get
    into the same state with the same rows so far (a frame 2 ms late and a lost one, whose
    follower E2E drops, leave the receiver the same samples) go on as one."""
    base = make() if make is not None else Rig(scenario, cal=cal)
    todo = sorted(set(at_steps))
    runs, points = [], []

    def finish(r: _Run, conv):
        tw = r.rig
        slip = np.where(np.arange(len(tw.slip)) >= tw.log_from, tw.slip, np.nan)
        rows = tuple(tw.rows(c).copy() for c in ("sample_step", "phase", "slip_ref_rad_s"))
        for kind, f, before in [(r.kind, r.fault, ([], []))] + r.merged:
            after = _off_timing(f, tw)
            points.append(WalkPoint(kind, f, tw.log_from, conv, sorted(set(before[0] + after[0])),
                                    sorted(set(before[1] + after[1])), rows, slip))

    i = 0
    base_i0 = None  # the undisturbed run's first inertia-phase row
    while True:
        while i < len(todo) and base.step == todo[i] - 1:
            for kind, (msg, window_s, delay_s) in kinds.items():
                f = WireFault(msg, todo[i] * SAMPLE_S, window_s, delay_s)
                runs.append(_Run(kind, f, base.fork(f)))
            i += 1
        going = base.advance()
        if base_i0 is None and base.tcu.log.n > from_row and base.rows("phase")[-1] == INERTIA:
            base_i0 = base.tcu.log.n - 1
        s = base.step
        keep, groups = [], {}
        for r in runs:
            tw, f = r.rig, r.fault
            while going and not tw.done and tw.step < s:
                tw.advance()
            if not going or tw.done:
                finish(r, None)
            elif s >= f.last_step + 3 and same_run(base, tw):
                finish(r, s)
            elif s >= f.last_step + 3 and _inertia_over(tw, base_i0 is not None and base_i0 < tw.log_from):
                finish(r, None)
            else:
                group = groups.setdefault(f.at_s, [])
                twin = next((o for o in group if s >= max(f.last_step, o.fault.last_step) + 3
                             and same_run(o.rig, tw) and _same_rows(o.rig, tw)), None)
                if twin is not None:
                    twin.merged += [(r.kind, f, _off_timing(f, tw))] + r.merged
                else:
                    keep.append(r)
                    group.append(r)
        runs = keep
        if not going:
            break
    for p in points:
        p.splice(base, from_row)
    return base, points
