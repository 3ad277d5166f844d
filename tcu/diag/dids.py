"""The TCU's data identifiers (DIDs): one table, used by the server to answer 0x22/0x2E, by
the tester's codecs and in docs/diagnostics.md. Every value is big-endian; physical value
= raw x scale."""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from importlib import metadata

from ..calibration import Calibration, TABLE_BOUNDS, envelope
from ..phases import ControllerKind, ShiftPhase
from ..shift_schedule import BOUNDS as SCHEDULE_BOUNDS, SECTION as SCHEDULE, ShiftSchedule

__all__ = ["Did", "DIDS", "BY_ID", "CAL_DIDS", "SNAPSHOT_DIDS", "IDENTIFICATION", "did_table_markdown"]


@dataclass(frozen=True)
class Did:
    did: int
    name: str
    fmt: str  # struct format of the raw value ('>h', '>f', '>5f' a table of 5, ...) or 'ascii:N' (N characters)
    scale: float = 1.0
    unit: str = ""
    kind: str = "live"  # 'ident' | 'live' | 'cal' (writable with 0x2E)
    cal_key: str | None = None  # 'section.field' of the calibration or 'shift_schedule.field', for 'cal'
    lo: float = -math.inf  # the range a write must fall in (cal; each value of a table)
    hi: float = math.inf
    choices: tuple[str, ...] = ()  # enumerated values, index = raw

    @property
    def size(self) -> int:
        return int(self.fmt.split(":")[1]) if self.fmt.startswith("ascii:") else struct.calcsize(self.fmt)

    @property
    def count(self) -> int:
        """How many values: 1, or a table's length (a fixed-size map, as in a real ECU)."""
        return 1 if self.fmt.startswith("ascii:") else self.size // struct.calcsize(">" + self.fmt[-1])

    def in_range(self, value) -> bool:
        """A write's value (a table's every value) is finite and within the write range."""
        vals = value if self.count > 1 else (value,)
        return all(isinstance(v, float) and math.isfinite(v) and self.lo <= v <= self.hi for v in vals)

    def encode(self, value) -> bytes:
        """The raw bytes of a physical value (clamped into the raw range, never raising for a
        live value that ran outside it: a diagnostic read must not fail on a wild value)."""
        if self.fmt.startswith("ascii:"):
            return str(value).encode("ascii", "replace")[: self.size].ljust(self.size, b" ")
        if self.fmt.endswith("f"):
            vals = tuple(value) if self.count > 1 else (value,)
            if len(vals) != self.count:
                raise ValueError(f"DID 0x{self.did:04X} {self.name}: expected {self.count} values, got {len(vals)}")
            return struct.pack(self.fmt, *(float(v) for v in vals))
        raw = 0 if value != value else round(float(value) / self.scale)
        bits = 8 * self.size
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if self.fmt[-1].islower() else (0, (1 << bits) - 1)
        return struct.pack(self.fmt, min(max(raw, lo), hi))

    def decode(self, data: bytes):
        if len(data) != self.size:
            raise ValueError(f"DID 0x{self.did:04X} {self.name}: expected {self.size} bytes, got {len(data)}")
        if self.fmt.startswith("ascii:"):
            return data.decode("ascii", "replace").rstrip()
        if self.count > 1:
            return tuple(float(v) for v in struct.unpack(self.fmt, data))
        (raw,) = struct.unpack(self.fmt, data)
        if self.choices:
            return self.choices[raw] if raw < len(self.choices) else raw
        return float(raw) if self.fmt.endswith("f") else raw * self.scale if self.scale != 1.0 else raw


@dataclass(frozen=True)
class Identification:
    vin: str = "WTCUHIL0000000001"  # 17 characters (ISO 3779)
    serial_number: str = "TCUHIL-000001"
    software_version: str = ""

    def value(self, name: str) -> str:
        if name == "software_version":
            return self.software_version or _package_version()
        return getattr(self, name)


def _package_version() -> str:
    try:
        return metadata.version("tcu-hil")
    except metadata.PackageNotFoundError:
        return "unknown"


IDENTIFICATION = Identification()
_PHASES = tuple(p.name.lower() for p in sorted(ShiftPhase, key=int))
_KINDS = tuple(k.name.lower().replace("_", "-") for k in sorted(ControllerKind, key=int))
_SESSIONS = ("none", "default", "programming", "extended")

DIDS: tuple[Did, ...] = (
    Did(0xF190, "vin", "ascii:17", kind="ident"),
    Did(0xF18C, "serial_number", "ascii:16", kind="ident"),
    Did(0xF195, "software_version", "ascii:8", kind="ident"),
    Did(0xF186, "active_session", ">B", kind="ident", choices=_SESSIONS),
    Did(0x0100, "sim_time", ">I", 0.001, "s"),
    Did(0x0101, "current_gear", ">B"),
    Did(0x0102, "target_gear", ">B"),
    Did(0x0103, "shift_phase", ">B", choices=_PHASES),
    Did(0x0104, "turbine_speed", ">h", 0.1, "rad/s"),
    Did(0x0105, "clutch_b_slip", ">h", 0.1, "rad/s"),
    Did(0x0106, "pressure_b_est", ">h", 0.1, "kPa"),
    Did(0x0107, "integral_state", ">f", 1.0, "rad"),
    Did(0x0108, "loop_overruns", ">I"),
    Did(0x0109, "controller_kind", ">B", choices=_KINDS),
    Did(0x010A, "output_speed", ">h", 0.1, "rad/s"),
    Did(0x010B, "engine_speed", ">h", 0.1, "rad/s"),
    Did(0x0110, "calibration_pending", ">B"),
    Did(0x0111, "calibration_applied_at", ">I", 0.001, "s"),
    # the write ranges are the calibration's own envelope (tcu.calibration.envelope)
    *(Did(did, name, ">f", 1.0, unit, "cal", key, *envelope(key)) for did, name, unit, key in (
        (0x0200, "kappa1", "1/s", "slip_controller.kappa1_per_s"),
        (0x0201, "kappa2", "1/s", "slip_controller.kappa2_per_s"),
        (0x0202, "h", "1/s^2", "slip_controller.h_per_s2"),
        (0x0203, "kappa1_without_integral", "1/s", "slip_controller.kappa1_without_integral_per_s"),
        (0x0204, "tau2", "s", "slip_controller.tau2_s"),
        (0x0205, "observer_l1", "", "observer.l1"),
        (0x0206, "observer_l2", "", "observer.l2"))),
    # the shift schedule (docs/shift-schedule.md): the up line is the calibration's, the down
    # line and the guards the schedule's; tables as fixed-size maps of the shipped length
    *(Did(did, name, f">{len(getattr(obj, key.split('.')[1]))}f", 1.0, unit, "cal", key, *bounds)
      for did, name, unit, key, obj, bounds in (
        (0x0210, "upshift_pedal_pct", "%", "shift.upshift_throttle_pct", Calibration().shift,
         TABLE_BOUNDS["upshift_throttle_pct"]),
        (0x0211, "upshift_speed_kmh", "km/h", "shift.upshift_speed_kmh", Calibration().shift,
         TABLE_BOUNDS["upshift_speed_kmh"]),
        (0x0212, "downshift_pedal_pct", "%", f"{SCHEDULE}.downshift_pedal_pct", ShiftSchedule(),
         SCHEDULE_BOUNDS["downshift_pedal_pct"]),
        (0x0213, "downshift_speed_kmh", "km/h", f"{SCHEDULE}.downshift_speed_kmh", ShiftSchedule(),
         SCHEDULE_BOUNDS["downshift_speed_kmh"]))),
    *(Did(did, name, ">f", 1.0, unit, "cal", f"{SCHEDULE}.{name}", *SCHEDULE_BOUNDS[name])
      for did, name, unit in (
        (0x0220, "hysteresis_min_kmh", "km/h"), (0x0221, "min_time_in_gear_s", "s"),
        (0x0222, "hunting_window_s", "s"), (0x0223, "hunting_pedal_band_pct", "%"),
        (0x0224, "kickdown_pedal_pct", "%"), (0x0225, "kickdown_rate_pct_per_s", "%/s"),
        (0x0226, "kickdown_release_pct", "%"), (0x0227, "kickdown_speed_max_kmh", "km/h"),
        (0x0228, "pedal_rate_filter_s", "s"), (0x0229, "power_on_pedal_min_pct", "%"),
        (0x022A, "downshift_gain_scale", ""), (0x022B, "liftfoot_rate_pct_per_s", "%/s"),
        (0x022C, "power_off_ref_duration_s", "s"), (0x022D, "power_off_fill_margin_kpa", "kPa"),
        (0x022E, "downshift_release_band_kpa", "kPa"), (0x022F, "downshift_sync_filter_s", "s"),
        (0x0230, "power_off_fill_ramp_kpa_per_s", "kPa/s"), (0x0231, "power_off_bite_slip_rad_s", "rad/s"),
        (0x0232, "power_off_fill_max_s", "s"), (0x0233, "coast_downshift_lead_s", "s"),
        (0x0234, "coast_downshift_margin_kmh", "km/h"), (0x0235, "decel_filter_s", "s"))),
)
BY_ID = {d.did: d for d in DIDS}
BY_NAME = {d.name: d for d in DIDS}
CAL_DIDS = tuple(d for d in DIDS if d.kind == "cal")
# the freeze frame taken at a DTC's first failure (record 1 of 0x19 0x04), as these DIDs
SNAPSHOT_DIDS = tuple(BY_NAME[n] for n in ("sim_time", "turbine_speed", "clutch_b_slip", "output_speed",
                                           "engine_speed", "current_gear", "shift_phase"))


def did_table_markdown() -> str:
    """The DID table of docs/diagnostics.md (a test checks that the doc has it)."""
    rows = ["| DID | name | kind | bytes | raw | scale | unit | write range |", "|---|---|---|---|---|---|---|---|"]
    for d in DIDS:
        rng = f"{d.lo:g} .. {d.hi:g}" if d.kind == "cal" else ""
        raw = d.fmt if not d.choices else d.fmt + " " + "/".join(f"{i}={c}" for i, c in enumerate(d.choices))
        rows.append(f"| 0x{d.did:04X} | {d.name} | {d.kind} | {d.size} | `{raw}` | {d.scale:g} | {d.unit} | {rng} |")
    return "\n".join(rows)
