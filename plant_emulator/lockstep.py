"""The plant's side of the lockstep handshake (docs/timing.md, "Lockstep"), without bus and
clock, so that the process (plant_emulator.runner) and an in-process driver (tests) run the
same rules:

* after publishing step k (PLANT_Speeds last) wait for the TCU's step k, i.e. for its
  (k+1)-th step marker (the bus profile's: TCU_Debug, or an authentic TCU_ValveCmd where
  the command is the marker);
* then step with the latest valid command as of the TCU's step k-1 (the one-sample bus
  delay of `tcu-hil sim`); timeouts run on virtual time, so a missing command still
  advances the plant and three in a row de-energize;
* if the bus kept step k's PLANT_Speeds off the wire (a fault held it back or dropped it;
  frames of earlier steps it lets go meanwhile make no step of the TCU's), the TCU takes
  step k only on the PLANT_Time of step k+1: then wait for it right after sending that, so
  the frame order stays reproducible.

``start()`` publishes step 0 and ``go_on()`` does what comes next; each returns the number
of TCU steps (markers) to have seen before ``go_on()`` may be called again (None: n_max
reached). The caller hands received frames to ``take`` meanwhile. All state is plain data
(a run can be copied between two calls).
"""
from __future__ import annotations

from typing import Callable

import can

from dbc.messages import SAMPLE_S

from .plant_frames import PlantCanIO
from .plant import Plant, ValveCommand

__all__ = ["LockstepPlant"]


class LockstepPlant:
    def __init__(self, plant: Plant, io: PlantCanIO, *, send: Callable[[can.Message], None],
                 speeds_went_out: Callable[[], bool], marker_id: int, marker_needs_auth: bool = False,
                 log: Callable[[int, ValveCommand, bool], None] | None = None, n_max: int) -> None:
        self.plant, self.io = plant, io
        self.send, self.speeds_went_out, self.log = send, speeds_went_out, log
        self.marker_id, self.marker_needs_auth = marker_id, marker_needs_auth
        self.n_max = n_max
        self.markers = 0  # TCU steps seen
        self.k = 0  # the step published last
        self.now_s = 0.0  # virtual time at which received frames are judged
        self.latest: ValveCommand | None = None
        self._after: dict[int, ValveCommand] = {}  # TCU step -> latest valid command as of its marker
        self._sent = True  # step k's PLANT_Speeds went on the wire
        self._rest: list[can.Message] | None = None  # step k's frames after PLANT_Time, not yet sent

    def take(self, frame: can.Message) -> None:
        """One received frame: a command, and maybe the TCU's step marker (a secured command
        only when authentic: a forged one is not the TCU's step)."""
        cmd = self.io.receive(frame, self.now_s)
        if cmd is not None:
            self.latest = cmd
        if frame.arbitration_id == self.marker_id and not frame.is_extended_id \
                and (cmd is not None or not self.marker_needs_auth):
            self._after[self.markers] = self.latest
            self.markers += 1

    def start(self, power_on: ValveCommand) -> int | None:
        self.latest = power_on
        self._after = {-1: power_on}
        return self._publish(0, power_on, False)

    def go_on(self) -> int | None:
        if self._rest is not None:  # the TCU took step k-1 on our PLANT_Time: the rest of step k
            rest, self._rest = self._rest, None
            for f in rest:
                self.send(f)
            return self._published()
        return self._step()

    def _publish(self, k: int, applied: ValveCommand, deen: bool) -> int | None:
        if self.log is not None:
            self.log(k, applied, deen)
        frames = list(self.io.frames(self.plant.y, k, deen))
        self.send(frames[0])  # PLANT_Time
        if not self._sent:
            self._rest = frames[1:]
            return k  # the TCU's step k-1
        for f in frames[1:]:
            self.send(f)
        return self._published()

    def _published(self) -> int | None:
        k = self.k
        if k >= self.n_max:
            return None
        self._sent = self.speeds_went_out()  # (PLANT_Speeds is the step's last frame)
        self.now_s = (k + 1) * SAMPLE_S
        self.io.expect_step(k + 1)
        return k + 1 if self._sent else self._step()  # the TCU's step k

    def _step(self) -> int | None:
        k = self.k
        deen = self.io.timed_out(self.now_s)
        applied = ValveCommand(0.0, 0.0) if deen else self._after.pop(k - 1, self.latest)
        self.plant.step_raw(applied.valve_a_current_a, applied.valve_b_current_a, SAMPLE_S)
        self.k = k + 1
        return self._publish(k + 1, applied, deen)
