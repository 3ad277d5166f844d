"""The TCU node's diagnostics: the UDS server, its ISO-TP transport, the DTC memory and its
monitors, tied to one node (tcu.node.TcuNode).

Budget (docs/diagnostics.md): in the 1 ms tick only ``after_step`` runs: a few attribute
checks, the routine's valve override, the monitors every 10th step, the server's timers.
Everything else is ``work``: one item per call (send one response frame, run the ISO-TP
state machines over what came, or answer one request), called in the node's idle time in
realtime and after each step in lockstep. Nothing here blocks; the file is written by a
thread (tcu.diag.nvm).
"""
from __future__ import annotations

import random
import sys
from pathlib import Path

from .. import core
from ..tcu_frames import STATUS_PERIOD_TICKS
from .dtc_memory import DtcMemory
from .live import LiveData, Monitors
from .nvm import NvmWriter, load_memory
from .server import DiagServer, apply_cal_values, cal_values_of
from .transport import ServerTransport

__all__ = ["Diagnostics"]

_O = core.O
# the monitors' rate: that of TCU_Status (its DBC period), where the same faults show as flags
EVALUATION_PERIOD_STEPS = STATUS_PERIOD_TICKS


class Diagnostics:
    def __init__(self, node, *, nvm_path: Path | None = None, rng: random.Random | None = None,
                 prog: str = "tcu") -> None:
        self.node = node
        self.memory = DtcMemory()
        self.nvm_path = Path(nvm_path) if nvm_path else None
        self.loaded_from_nvm = False
        if self.nvm_path is not None:
            data = load_memory(self.nvm_path, prog)
            if data is not None:
                try:
                    self.memory.load_dict(data)
                    self.loaded_from_nvm = True
                except (ValueError, KeyError, TypeError) as exc:
                    print(f"{prog}: warning: DTC memory {self.nvm_path}: {exc}; starting empty",
                          file=sys.stderr, flush=True)
        self.memory.start_cycle()  # this power-on is a new operation cycle
        self.writer = NvmWriter(self.nvm_path, prog) if self.nvm_path is not None else None
        self.live = LiveData(node)
        self.base_cal, self.base_schedule = node.cal, node.schedule
        self.server = DiagServer(self.memory, self.live, cal_values_of(node.cal, node.schedule),
                                 rng=rng or random.Random(),
                                 validate=lambda values: apply_cal_values(self.base_cal, self.base_schedule, values))
        self.transport = ServerTransport()
        self.monitors = Monitors(node, self.memory, self.live)
        self.resets: list[dict] = []
        self._prepared = None  # (calibration, schedule, prepared) of the written values, made in idle time
        self._prepared_for: dict | None = None  # the written values it was made from

    def start(self) -> None:
        """The loop starts: requests that came while the TCU was not yet running are dropped
        (an ECU that boots does not answer what it never saw)."""
        self.transport.discard_input()

    # --- the tick -----------------------------------------------------------------------
    def feed(self, frame) -> bool:
        return self.transport.feed(frame)

    def after_step(self, k: int, t_s: float, out) -> None:
        """After the logic's step k (its output row ``out``), before the command is sent."""
        srv = self.server
        ov = srv.routine.valve_override() if srv.routine.running else None
        if k % EVALUATION_PERIOD_STEPS == 0:
            self.monitors.evaluate(t_s)
            if self.memory.changed and self.writer is not None:
                self.memory.changed = False
                self.writer.submit(self.memory.to_dict())
        resp = srv.tick(t_s)
        if resp is not None:
            self.transport.send(resp)
        if ov is not None and srv.routine.running:
            out[_O.valve_a_current_a], out[_O.valve_b_current_a] = ov
        if self._prepared is not None and self.live.phase_idle and self._prepared_for == srv.cal_values:
            srv.take_calibration(t_s)
            cal, schedule, prepared = self._prepared
            self._prepared = None
            # copies: its constants and tables were built in idle time
            self.node.set_calibration(cal, prepared, schedule=schedule)

    # --- idle time ----------------------------------------------------------------------
    def work(self, send, now_s: float) -> int:
        """One item of diagnostic work; 1 if it did something. ``send(frame)`` puts a frame on the bus."""
        tr, srv = self.transport, self.server
        if tr.outbox:
            send(tr.outbox.popleft())
            return 1
        if tr.has_input:
            tr.process()
            return 1
        req = tr.request()
        if req is not None:
            resp = srv.handle(req[0], now_s, functional=req[1])
            if resp is not None:
                tr.send(resp)
            return 1
        if srv.cal_pending and (self._prepared is None or self._prepared_for != srv.cal_values):
            # checked at the write: never raises
            cal, schedule = apply_cal_values(self.base_cal, self.base_schedule, srv.cal_values)
            self._prepared = (cal, schedule, self.node.prepare_calibration(cal, schedule))
            self._prepared_for = dict(srv.cal_values)
            return 1
        if srv.reset_request and not tr.busy:
            self._reset(srv.reset_request == "hard", now_s)
            return 1
        return 0

    def _reset(self, hard: bool, now_s: float) -> None:
        self.resets.append({"kind": "hard" if hard else "soft", "at_s": round(now_s, 6)})
        self.server.reset(hard)
        if hard:
            self._prepared = None
            self.node.power_on_logic(self.base_cal, self.base_schedule)
            self.memory.start_cycle()

    # --- end ----------------------------------------------------------------------------
    def close(self) -> None:
        if self.writer is not None:
            self.writer.close(self.memory.to_dict())

    def report(self) -> dict:
        m = self.memory
        return {"requests": self.server.requests, "negative_responses": self.server.negative,
                "operation_cycle": m.operation_cycle, "loaded_from_nvm": self.loaded_from_nvm,
                "nvm": str(self.nvm_path) if self.nvm_path else None,
                "dtcs": {d.code: m.status[d.number] for d in m.dtcs if m.status[d.number] & 0x2F},
                "calibration_writes": self.server.writes, "resets": self.resets,
                "dropped_frames": self.transport.dropped,
                "nvm_writes": self.writer.writes if self.writer else 0}
