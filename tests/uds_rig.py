"""An in-memory lockstep rig for the diagnostics tests: the compiled plant, the TCU node with
its UDS server, and a tester's ISO-TP stack (can-isotp), connected by lists of frames, in one
thread and on simulated time (no bus, no clock, no sleep). The frames and the step order
are those of the lockstep processes: the TCU steps on step k's frames, the plant applies the
command of the TCU's step k-1."""
from __future__ import annotations

import dataclasses
import random
from collections import deque

import isotp
import numpy as np
from udsoncan import Response

from dbc.messages import SAMPLE_S
from plant_emulator.core import Y as _Y
from plant_emulator.plant_frames import PlantCanIO
from plant_emulator.plant import Plant
from plant_emulator.scenario import load_scenario
from tcu.calibration import load_calibration
from tcu.diag.transport import queued_layer
from tcu.node import TcuNode

T = SAMPLE_S
SELECTOR_D = 3


class PedalScript(Plant):
    """The plant with the driver's pedal (and brake) scripted: linear between (time s, pedal %)
    or (time s, pedal %, brake bar) knots, held beyond the last; selector D (a manoeuvre, where
    a drive cycle's driver model would choose its own pedal)."""

    def __init__(self, knots, params=None) -> None:
        super().__init__(params if params is not None else load_scenario("nominal"))
        knots = [tuple(k) + (0.0,) * (3 - len(k)) for k in knots]
        self.knot_t, self.knot_pedal, self.knot_brake = (tuple(float(x) for x in col) for col in zip(*knots))

    def step_raw(self, ia, ib, dt_s=1e-3):
        t = self.t_s
        self.set_inputs(float(np.interp(t, self.knot_t, self.knot_pedal)),
                        float(np.interp(t, self.knot_t, self.knot_brake)), SELECTOR_D, 0.0)
        return super().step_raw(ia, ib, dt_s)


class Rig:
    def __init__(self, scenario="nominal", controller="ofb-int", *, cal=None, nvm=None, launch_delay_s=None,
                 diagnostics=True, padding=None, seed=1, params=None, max_duration_s=12.0, driver=False,
                 after_shift_s=0.3, plant=None):
        params = params or load_scenario(scenario)
        if launch_delay_s is not None:
            params = dataclasses.replace(params, driver=dataclasses.replace(params.driver,
                                                                            launch_delay_s=launch_delay_s))
        self.plant = plant if plant is not None else Plant(params)  # (a CyclePlant: a drive cycle)
        # driver: the plant sends DRIVER_Demand and the TCU takes the driver's demand from it
        self.pio = PlantCanIO(start_s=0.0, driver=driver)
        self.node = TcuNode(cal or load_calibration(), controller, mode="lockstep", max_duration_s=max_duration_s,
                            after_shift_s=after_shift_s, diagnostics=diagnostics, nvm_path=nvm, diag_rng=random.Random(seed),
                            driver=driver)
        tp = {"tx_padding": padding, "tx_data_min_length": 8 if padding is not None else None, "blocking_send": False}
        self.to_tester, self.tester = queued_layer(0x7E9, 0x7E1, self._tester_tx, tp)
        _, self.functional = queued_layer(0x7E9, 0x7DF, self._tester_tx, tp)  # sends only
        self.sent_by_tcu = []
        self.drop = None  # drop(frame, k) -> True: a plant frame of step k kept off the wire
        self.k = 0
        self.running = True
        self.prev_cmd = None
        self.output_speeds = deque(maxlen=64)  # the plant's true output speed of the last steps (rad/s)
        for f in self.node.power_on_frames():
            self.pio.receive(f, 0.0)
        self._plant_frames(0)

    def _tester_tx(self, msg):
        import can
        self.node.receive(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                                      is_extended_id=False), self.k * T)

    def _plant_frames(self, k):
        cmd, deen = self.pio.command(k * T)
        self._pending = list(self.pio.frames(self.plant.outputs() if k == 0 else self.plant.y, k, deen))

    def step(self) -> bool:
        """One 1 ms step of both nodes, then the diagnostic work and the tester's stack."""
        if not self.running:
            return False
        node, k = self.node, self.k
        steps = []
        for f in self._pending:
            if self.drop is not None and self.drop(f, k):
                continue
            steps += list(node.lockstep_steps(f))
        for s in steps:
            if not node.compute(s, s * T):
                self.running = False
                return False
            for g in node.frames(s, s * T):
                self.pio.receive(g, (k + 1) * T)
        cmd, deen = self.pio.command((k + 1) * T)
        applied = self.prev_cmd if self.prev_cmd is not None else cmd
        self.prev_cmd = cmd
        self.plant.step_raw(applied.valve_a_current_a, applied.valve_b_current_a, T)
        self.output_speeds.append(float(self.plant.y[_Y.output_speed_rad_s]))
        self.k = k + 1
        self._pending = list(self.pio.frames(self.plant.y, self.k, deen))
        self.service()
        return True

    def service(self):
        """The TCU's diagnostic work (bounded, as its idle time would do) and the tester's stack."""
        self.node.diag_work_after_step(self._tcu_sent, budget=64)
        self.tester.process()
        self.functional.process()

    def _tcu_sent(self, frame):
        self.sent_by_tcu.append(frame)
        self.to_tester.append(isotp.CanMessage(arbitration_id=frame.arbitration_id, data=bytes(frame.data),
                                               dlc=frame.dlc, extended_id=False))

    def run_until(self, t_s: float) -> None:
        while self.k * T < t_s and self.step():
            pass

    def request(self, payload: bytes, *, functional=False, max_steps=3000) -> bytes | None:
        """Send one request; step until its final response (skipping 0x78 pending); None if none."""
        stack = self.functional if functional else self.tester
        stack.send(bytes(payload))
        stack.process()
        for _ in range(max_steps):
            self.service()
            resp = self.tester.recv()
            if resp is not None:
                resp = bytes(resp)
                if len(resp) == 3 and resp[0] == 0x7F and resp[2] == 0x78:
                    continue
                return resp
            if not self.step():
                break
        return None

    def exchange(self, payload: bytes, *, functional=False, silence_s=0.065, pending_s=5.2):
        """Send one request and record every response (time s, payload) up to the final one
        (not 0x78); silence_s without a response (pending_s after a 0x78) ends it as well.
        Returns (request time, responses, a response that came before the request or None)."""
        stray = self.tester.recv()
        stack = self.functional if functional else self.tester
        stack.send(bytes(payload))
        stack.process()
        t0 = self.k * T
        out, deadline = [], t0 + silence_s
        while self.k * T <= deadline + 1e-9:
            self.service()
            r = self.tester.recv()
            if r is not None:
                r = bytes(r)
                out.append((self.k * T, r))
                if not (len(r) == 3 and r[0] == 0x7F and r[2] == 0x78):
                    break
                deadline = self.k * T + pending_s
                continue
            if not self.step():
                raise RuntimeError("the rig's run ended during an exchange: give it a longer max_duration_s")
        return t0, out, None if stray is None else bytes(stray)

    def response(self, service, payload: bytes, **kw) -> Response:
        """udsoncan's own interpretation of the response to a request made by its service class."""
        raw = self.request(payload, **kw)
        assert raw is not None, f"no response to {payload.hex()}"
        resp = Response.from_payload(raw)
        assert resp.valid, raw.hex()
        return resp
