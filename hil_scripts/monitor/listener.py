"""The monitor's passive bus listener: every frame on the bus, decoded with the run's message
set through the nodes' own codec (dbc.codec.Codec: E2E and, with a key, SecOC checked as a
receiver checks them), into the decimating buffer and the counters the page shows. It never
sends. Frames are stamped with the run's time (SimTime, as the recorder's virtual clock
stamps a lockstep trace), so a lockstep run, which steps faster than real time, plots on its
own time axis. Every frame is counted and checked (E2E, SecOC); the values of a plotted
message are decoded from its last valid frame in each bucket of the chart. Pure apart from
``time.process_time`` in ``tick`` (the monitor's CPU use)."""
from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass

import can

from dbc.busload import fd_frame_bits, frame_bits
from dbc.codec import Codec
from dbc.messages import STATUS, TRUTH

from hil_scripts.monitor.buffer import Decimator
from hil_scripts.nodes.recorder import VirtualClock


@dataclass(frozen=True)
class Panel:
    name: str
    title: str
    signals: tuple[str, ...]  # by signal name (the contract); a name the DBC lacks is left out


# The strip chart, top to bottom. The drive panel shows the cycle's signals (AccelPedal,
# CycleSpeed) once the message set carries them; until then what the bus has.
PANELS = (
    Panel("slip", "clutch-B slip and reference [rad/s]", ("ClutchBSlip", "SlipRef", "SlipError")),
    Panel("pressure", "clutch pressures [kPa]", ("PressureB", "PressureB_Est", "PressureB_Des", "PressureA")),
    Panel("current", "valve currents [A]", ("ValveB_Current", "ValveA_Current")),
    Panel("speed", "speeds [rad/s]", ("TurbineSpeed", "EngineSpeed", "OutputSpeed")),
    Panel("drive", "gear, throttle / pedal [%], vehicle speed [m/s]",
          ("CurrentGear", "TargetGear", "ThrottlePos", "AccelPedal", "VehicleSpeed", "CycleSpeed")),
)
PHASE = "ShiftPhase"
# Flags shown as a table: the TCU's fault flags and the plant's reactions
FLAG_MESSAGES = (STATUS, TRUTH)
FLAG_PREFIXES = ("Fault_", "ShiftInhibit", "ValveSaturated", "LoopOverruns", "ValvesDeenergized",
                 "CommandSecOCFailed")
# The run's time went back by more than this: another run started on the bus
RESTART_S = 0.5
# A signal's value is shown for this many of its message's periods after its frame; later, a
# gap: the message stopped, or the monitor lost frames (a starved monitor beside a lockstep run)
MAX_AGE_PERIODS = 1.5


class BusView(can.Listener):
    """Feed it every frame (``on_message_received``); read ``buffer``, ``flags``, ``table``."""

    def __init__(self, profile, *, secoc_key: bytes | None = None, bucket_s: float = 0.02,
                 window_s: float = 20.0) -> None:
        self.profile = profile
        self.db = db = profile.database()
        self.codec = Codec(db, secoc_key=secoc_key)
        self.clock = VirtualClock(db)
        carriers = {s.name: m.name for m in db.messages for s in m.signals}
        self.panels = [Panel(p.name, p.title, tuple(s for s in p.signals if s in carriers)) for p in PANELS]
        self.columns = [s for p in self.panels for s in p.signals] + [PHASE]
        self.wanted: dict[str, list[str]] = {}
        for s in self.columns:
            self.wanted.setdefault(carriers[s], []).append(s)
        self.phase_names = {int(k): str(v) for k, v in db.get_message_by_name(STATUS).signals[
            [s.name for s in db.get_message_by_name(STATUS).signals].index(PHASE)].choices.items()}
        self.flag_names = {m: [s.name for s in db.get_message_by_name(m).signals if s.name.startswith(FLAG_PREFIXES)]
                           for m in FLAG_MESSAGES}
        self.flags = {s: {"value": None, "frames_set": 0} for ss in self.flag_names.values() for s in ss}
        self.names = {m.frame_id: m.name for m in db.messages}
        self.periods_ms = {m.name: m.cycle_time for m in db.messages}
        # a value is current for its message's period and a half; then a gap (buffer doc)
        self.buffer = Decimator(self.columns, bucket_s, window_s,
                                {s: MAX_AGE_PERIODS * self.periods_ms[m] / 1000.0
                                 for m, ss in self.wanted.items() if self.periods_ms.get(m) for s in ss})
        self.bus_time_s = {m.frame_id: self._bus_time(m.length, m.is_fd) for m in db.messages}
        self.frames: Counter[int] = Counter()
        self.bus_s: Counter[int] = Counter()  # seconds of bus time per ID
        self.t_s = math.nan  # the run's time of the last frame
        # Each plotted message's last valid frame in the current bucket, decoded when the
        # bucket is over: a row holds the values at the bucket's last frame of each message,
        # so decoding every frame (5 a millisecond) was 5-20x the work for the same rows.
        self._pending: dict[str, tuple[float, bytes]] = {}
        self._bucket: int | None = None
        self.restarts = 0
        self.table: list[dict] = []  # per message, made by tick()
        self.cpu_percent: float | None = None  # over the last tick
        self.busy_cpu_s = self.busy_wall_s = 0.0  # over the ticks that saw frames
        self._last_tick: tuple | None = None

    def _bus_time(self, length: int, fd: bool) -> float:
        nominal = self.profile.nominal_bitrate_bps
        if fd:
            nom, data = fd_frame_bits(length)
            return nom / nominal + data / (self.profile.data_bitrate_bps or nominal)
        return frame_bits(min(length, 8)) / nominal

    def on_message_received(self, msg: can.Message) -> None:
        t = self.clock.stamp(msg)
        if t < self.t_s - RESTART_S:
            self._pending.clear()  # the other run's
            self.buffer.restart()
            self.restarts += 1
        self.t_s = t
        bucket = math.floor(t / self.buffer.bucket_s)
        if bucket != self._bucket:
            self._flush()
            self._bucket = bucket
        fid = msg.arbitration_id
        self.frames[fid] += 1
        bt = self.bus_time_s.get(fid)
        if bt is None:
            bt = self.bus_time_s[fid] = self._bus_time(len(msg.data), bool(msg.is_fd)) \
                if len(msg.data) <= 8 or msg.is_fd else 0.0
        self.bus_s[fid] += bt
        dec = self.codec.decode_frame(msg, t, values=False)
        if dec is None or not dec.valid:
            return  # counted by the codec (unknown, malformed, E2E or SecOC rejected)
        if dec.name in self.wanted:
            self._pending[dec.name] = (t, msg.data)
        flags = self.flag_names.get(dec.name)
        if flags:  # counted frame by frame
            values = self._values(dec.name, msg.data)
            for s in flags if values is not None else ():
                v = values[s]
                f = self.flags[s]
                f["value"] = v
                f["frames_set"] += bool(v)

    def _values(self, name: str, data) -> dict | None:
        try:
            return self.codec.signals_of(name, data)
        except Exception:  # a payload cantools cannot decode: counted as the codec counts it
            self.codec.malformed_frames += 1
            return None

    def _flush(self) -> None:
        """The bucket's last frame of each plotted message into the buffer, in time order."""
        for name, (t, data) in sorted(self._pending.items(), key=lambda item: item[1][0]):
            values = self._values(name, data)
            if values is not None:
                self.buffer.add(t, {s: float(values[s]) for s in self.wanted[name]})
        self._pending.clear()

    def tick(self, wall_s: float) -> None:
        """Once a second or so: frame rates (per second of the run's time, against the DBC's
        periods), bus load (per wall second, against the bit rate) and the monitor's CPU."""
        now = (wall_s, self.t_s, time.process_time(), dict(self.frames), dict(self.bus_s))
        last, self._last_tick = self._last_tick, now
        if last is None:
            return
        dw, dt, dcpu = now[0] - last[0], now[1] - last[1], now[2] - last[2]
        self.cpu_percent = 100.0 * dcpu / dw if dw > 0 else None
        if sum(now[3].values()) > sum(last[3].values()):  # a second with traffic: the bus's cost
            self.busy_cpu_s += dcpu
            self.busy_wall_s += dw
        counts = self.codec.counts()
        rows = []
        for fid in sorted(now[3]):
            name = self.names.get(fid, f"0x{fid:X}")
            n = now[3][fid] - last[3].get(fid, 0)
            rate = n / dt if dt > 0 else None
            e2e = counts["e2e"].get(name, {})
            sec = counts.get("secoc", {}).get(name, {})
            rows.append({
                "message": name, "id": f"0x{fid:03X}", "frames": now[3][fid],
                "dbc_period_ms": self.periods_ms.get(name), "rate_hz": rate,
                "period_ms": 1000.0 / rate if rate else None,
                "load_pct": 100.0 * (now[4][fid] - last[4].get(fid, 0.0)) / dw if dw > 0 else None,
                "e2e_crc": e2e.get("crc_errors"), "e2e_counter": e2e.get("counter_errors"),
                "e2e_timeouts": e2e.get("timeouts"),
                "secoc_rejected": sum(v for k, v in sec.items() if k in ("mac_errors", "stale")) if sec else None})
        self.table = rows

    def phase_name(self, value: float) -> str:
        return self.phase_names.get(int(value), "?") if math.isfinite(value) else "?"
