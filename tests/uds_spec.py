"""What the TCU's UDS server offers, transcribed by hand from docs/diagnostics.md (services,
sessions, sub-functions, DIDs, DTCs, the routine, the key, the timing), and the ISO 14229-1
constants the oracle (tests/uds_oracle.py) needs.

Nothing here is imported from tcu/: the oracle must be able to disagree with the server.
tests/test_diag_fuzz.py checks this transcription against the document's own tables, so a
change of the documented interface shows up as a failing test, not as a silent oracle change.
"""
from __future__ import annotations

from dataclasses import dataclass

DEFAULT, PROGRAMMING, EXTENDED = 0x01, 0x02, 0x03
ALL_SESSIONS = frozenset((DEFAULT, PROGRAMMING, EXTENDED))


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    sessions: frozenset[int]
    subs: frozenset[int] | None  # supported sub-functions (bit 7 clear); None: no sub-function parameter


def _svc(name, sessions, subs=None):
    return ServiceSpec(name, frozenset(sessions), None if subs is None else frozenset(subs))


# docs/diagnostics.md "Services": SID, sessions, sub-functions from the notes column
SERVICES: dict[int, ServiceSpec] = {
    0x10: _svc("DiagnosticSessionControl", ALL_SESSIONS, (DEFAULT, PROGRAMMING, EXTENDED)),
    0x3E: _svc("TesterPresent", ALL_SESSIONS, (0x00,)),
    0x22: _svc("ReadDataByIdentifier", ALL_SESSIONS),
    0x2E: _svc("WriteDataByIdentifier", (EXTENDED,)),
    0x27: _svc("SecurityAccess", (EXTENDED, PROGRAMMING), (0x01, 0x02)),
    0x19: _svc("ReadDTCInformation", (DEFAULT, EXTENDED), (0x01, 0x02, 0x04, 0x0A)),
    0x14: _svc("ClearDiagnosticInformation", (DEFAULT, EXTENDED)),
    0x85: _svc("ControlDTCSetting", (EXTENDED,), (0x01, 0x02)),
    0x11: _svc("ECUReset", ALL_SESSIONS, (0x01, 0x03)),
    0x31: _svc("RoutineControl", (EXTENDED,), (0x01, 0x02, 0x03)),
}
HARD_RESET, SOFT_RESET = 0x01, 0x03


@dataclass(frozen=True)
class DidSpec:
    did: int
    name: str
    size: int
    kind: str  # ident | live | cal
    lo: float | None = None  # write range (cal), as the document prints it
    hi: float | None = None
    values: int | None = None  # enumerations: the number of values the document lists
    count: int = 1  # a table (`>5f`): that many float32 values, the write range for each


# docs/diagnostics.md "Data identifiers"
DIDS: dict[int, DidSpec] = {d.did: d for d in (
    DidSpec(0xF190, "vin", 17, "ident"),
    DidSpec(0xF18C, "serial_number", 16, "ident"),
    DidSpec(0xF195, "software_version", 8, "ident"),
    DidSpec(0xF186, "active_session", 1, "ident", values=4),
    DidSpec(0x0100, "sim_time", 4, "live"),
    DidSpec(0x0101, "current_gear", 1, "live"),
    DidSpec(0x0102, "target_gear", 1, "live"),
    DidSpec(0x0103, "shift_phase", 1, "live", values=8),
    DidSpec(0x0104, "turbine_speed", 2, "live"),
    DidSpec(0x0105, "clutch_b_slip", 2, "live"),
    DidSpec(0x0106, "pressure_b_est", 2, "live"),
    DidSpec(0x0107, "integral_state", 4, "live"),
    DidSpec(0x0108, "loop_overruns", 4, "live"),
    DidSpec(0x0109, "controller_kind", 1, "live", values=3),
    DidSpec(0x010A, "output_speed", 2, "live"),
    DidSpec(0x010B, "engine_speed", 2, "live"),
    DidSpec(0x0110, "calibration_pending", 1, "live", values=2),
    DidSpec(0x0111, "calibration_applied_at", 4, "live"),
    DidSpec(0x0200, "kappa1", 4, "cal", 1.135, 454.0),
    DidSpec(0x0201, "kappa2", 4, "cal", 1.0, 5000.0),
    DidSpec(0x0202, "h", 4, "cal", 22.7, 9080.0),
    DidSpec(0x0203, "kappa1_without_integral", 4, "cal", 5.0, 2000.0),
    DidSpec(0x0204, "tau2", 4, "cal", 7.65e-05, 0.0306),
    DidSpec(0x0205, "observer_l1", 4, "cal", -32140.0, -80.35),
    DidSpec(0x0206, "observer_l2", 4, "cal", -53780.0, -134.45),
    DidSpec(0x0210, "upshift_pedal_pct", 20, "cal", 0.0, 100.0, count=5),
    DidSpec(0x0211, "upshift_speed_kmh", 20, "cal", 0.0, 300.0, count=5),
    DidSpec(0x0212, "downshift_pedal_pct", 20, "cal", 0.0, 100.0, count=5),
    DidSpec(0x0213, "downshift_speed_kmh", 20, "cal", 0.0, 300.0, count=5),
    DidSpec(0x0220, "hysteresis_min_kmh", 4, "cal", 0.0, 100.0),
    DidSpec(0x0221, "min_time_in_gear_s", 4, "cal", 0.0, 60.0),
    DidSpec(0x0222, "hunting_window_s", 4, "cal", 0.0, 60.0),
    DidSpec(0x0223, "hunting_pedal_band_pct", 4, "cal", 0.0, 100.0),
    DidSpec(0x0224, "kickdown_pedal_pct", 4, "cal", 0.0, 100.0),
    DidSpec(0x0225, "kickdown_rate_pct_per_s", 4, "cal", 1.0, 1e5),
    DidSpec(0x0226, "kickdown_release_pct", 4, "cal", 0.0, 100.0),
    DidSpec(0x0227, "kickdown_speed_max_kmh", 4, "cal", 0.0, 300.0),
    DidSpec(0x0228, "pedal_rate_filter_s", 4, "cal", 0.002, 5.0),
    DidSpec(0x0229, "power_on_pedal_min_pct", 4, "cal", 0.0, 100.0),
    DidSpec(0x022A, "downshift_gain_scale", 4, "cal", 0.05, 1.0),
    DidSpec(0x022B, "liftfoot_rate_pct_per_s", 4, "cal", 1.0, 1e5),
    DidSpec(0x022C, "power_off_ref_duration_s", 4, "cal", 0.05, 5.0),
    DidSpec(0x022D, "power_off_fill_margin_kpa", 4, "cal", 0.0, 500.0),
    DidSpec(0x022E, "downshift_release_band_kpa", 4, "cal", 0.0, 1000.0),
    DidSpec(0x022F, "downshift_sync_filter_s", 4, "cal", 0.001, 1.0),
    DidSpec(0x0230, "power_off_fill_ramp_kpa_per_s", 4, "cal", 0.0, 1e5),
    DidSpec(0x0231, "power_off_bite_slip_rad_s", 4, "cal", 0.0, 500.0),
    DidSpec(0x0232, "power_off_fill_max_s", 4, "cal", 0.0, 5.0),
    DidSpec(0x0233, "coast_downshift_lead_s", 4, "cal", 0.0, 5.0),
    DidSpec(0x0234, "coast_downshift_margin_kmh", 4, "cal", 0.0, 100.0),
    DidSpec(0x0235, "decel_filter_s", 4, "cal", 0.005, 5.0),
)}
CAL_DIDS = tuple(d for d in DIDS if DIDS[d].kind == "cal")
# docs/diagnostics.md 0x2E and docs/shift-schedule.md: a table's breakpoints strictly
# increasing; the down line at least hysteresis_min_kmh below the up line at every breakpoint
# of either line (linear between breakpoints, held beyond)
AXES = frozenset((0x0210, 0x0212))
UP_LINE, DOWN_LINE, HYSTERESIS = (0x0210, 0x0211), (0x0212, 0x0213), 0x0220
# the document prints the write ranges to 6 significant digits: a value this close to a
# printed bound may fall either side of the true one
RANGE_PRINT_RTOL = 1e-5

# docs/diagnostics.md "DTCs"
DTCS: dict[int, str] = {0x071700: "P0717", 0x071600: "P0716", 0xC10000: "U0100", 0xC40100: "U0401",
                        0x078000: "P0780", 0x084000: "P0840", 0xD30000: "U1300", 0xC10300: "U0103",
                        0xC40400: "U0404"}
AVAILABILITY_MASK = 0x7F  # bit 7 (warningIndicatorRequested) not supported
SNAPSHOT_RECORDS = frozenset((0x01, 0xFF))  # 0x19 0x04: record 1, or 0xFF (all)
SNAPSHOT_DIDS = frozenset((0x0100, 0x0104, 0x0105, 0x010A, 0x010B, 0x0101, 0x0103))
GROUP_ALL_DTCS = 0xFFFFFF

# docs/diagnostics.md "Routine 0x0301"
ROUTINE_ID = 0x0301
ROUTINE_RECORD_FMT = ">BhhH"  # status, turbine and engine speed (0.1 rad/s), time to pass (ms)
RUNNING, PASSED, FAILED, ABORTED, STOPPED = 0, 1, 2, 3, 4
ROUTINE_MAX_OUTPUT_RAD_S = 15.0
ROUTINE_PASS_RATIO, ROUTINE_ENGINE_MIN_RAD_S, ROUTINE_MAX_S = 0.7, 30.0, 1.0
NO_TIME = 0xFFFF
PROGRAMMING_STANDSTILL_RAD_S = 0.5

# docs/diagnostics.md "SecurityAccess"
MAX_ATTEMPTS = 3
LOCKOUT_S = 10.0
KEY_MASK, KEY_ADDEND = 0x5A3C96E1, 0x1234ABCD


def key_for(seed: bytes) -> bytes:
    """key = (rotl32(s XOR 0x5A3C96E1, 7) + 0x1234ABCD) mod 2^32, big-endian (the document's formula)."""
    s = int.from_bytes(seed, "big") ^ KEY_MASK
    rot = ((s << 7) | (s >> 25)) & 0xFFFFFFFF
    return ((rot + KEY_ADDEND) % (1 << 32)).to_bytes(4, "big")


# timing: DiagnosticSessionControl's response (P2 in ms, P2* in 10 ms) and the S3 timer
P2_MS, P2_STAR_MS = 50, 5000
S3_S = 5.0

# --- ISO 14229-1 ------------------------------------------------------------------------
NEGATIVE = 0x7F
RESPONSE_PENDING = 0x78
POSITIVE_OFFSET = 0x40
SUPPRESS_BIT = 0x80
# 7.5 (2020: 8.7): a functionally addressed request gets no response carrying these NRCs
SILENT_FUNCTIONAL = frozenset((0x11, 0x12, 0x31, 0x7E, 0x7F))
MAX_PAYLOAD = 4095  # ISO 15765-2 (classic CAN): the longest message; a longer response is NRC 0x14
# 0x19 0x01 DTCFormatIdentifier for 3-byte DTCs: SAE J2012-DA format 00, ISO 14229-1, SAE J2012-DA format 04
DTC_FORMATS = frozenset((0x00, 0x01, 0x04))
NRC_NAMES = {0x10: "generalReject", 0x11: "serviceNotSupported", 0x12: "subFunctionNotSupported",
             0x13: "incorrectMessageLengthOrInvalidFormat", 0x14: "responseTooLong", 0x21: "busyRepeatRequest",
             0x22: "conditionsNotCorrect", 0x24: "requestSequenceError", 0x31: "requestOutOfRange",
             0x33: "securityAccessDenied", 0x35: "invalidKey", 0x36: "exceededNumberOfAttempts",
             0x37: "requiredTimeDelayNotExpired", 0x78: "responsePending",
             0x7E: "subFunctionNotSupportedInActiveSession", 0x7F: "serviceNotSupportedInActiveSession"}
