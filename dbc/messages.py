"""Names of the contract's messages and the timing the DBC gives them.

The names are the contract (traces and outside tools rely on them); periods come from the
DBC's GenMsgCycleTime, so a node derives its send and timeout schedule from the message set,
as opendbc's parser derives counters and timeouts from message periods.
"""
from __future__ import annotations

from . import load_database

SPEEDS, POWERTRAIN, TRUTH, TIME = "PLANT_Speeds", "PLANT_Powertrain", "PLANT_Truth", "PLANT_Time"
VALVE_CMD, STATUS, DEBUG = "TCU_ValveCmd", "TCU_Status", "TCU_Debug"
# the driver's demand: sent by the plant process as the rest of the vehicle (docs/architecture.md)
DRIVER = "DRIVER_Demand"
# The loop period of both nodes: the period of their 1 ms control frames.
SAMPLE_S = 0.001


def period_s(name: str, db=None) -> float:
    """A message's period from the DBC (GenMsgCycleTime), in seconds."""
    m = (db or load_database()).get_message_by_name(name)
    if not m.cycle_time:
        raise ValueError(f"message {name}: expected a GenMsgCycleTime in the DBC, got none")
    return m.cycle_time / 1000.0


def period_ticks(name: str, db=None) -> int:
    """A message's period in 1 ms loop ticks (it is sent on ticks k % period_ticks == 0)."""
    return max(1, round(period_s(name, db) / SAMPLE_S))


# A restarted plant begins again at SimTime 0: its first frames come within this.
RESTART_SIMTIME_S = 0.050


def simtime_goes_on(new_s: float, last_s: float | None, period_s: float = SAMPLE_S) -> bool:
    """Whether a SimTime received after `last_s` is the plant's: SimTime only goes on (up to
    one period of its frame back, for a reader that counts steps between decimated frames),
    or begins again near 0 (a restarted plant). SimTime is not authenticated: a frame that
    names an earlier time (a spoofed resynchronisation hint, docs/secoc.md) is no step of the
    plant, and the tooling that keeps time by it ignores it."""
    return last_s is None or new_s >= last_s - period_s - 1e-9 or new_s <= RESTART_SIMTIME_S


def driver_message(db=None) -> str:
    """The message carrying the driver's demand (AccelPedal, BrakePressure, Selector):
    DRIVER_Demand, or PLANT_Powertrain in fd-secoc (a frame of its own would put that profile's
    whole set over its load budget)."""
    return carrier("AccelPedal", db)


def carrier(signal: str, db=None) -> str:
    """The message that carries `signal` in this message set (signal names are the contract;
    a profile may move a signal into another message, e.g. SimTime into PLANT_Truth)."""
    db = db or load_database()
    for m in db.messages:
        if any(s.name == signal for s in m.signals):
            return m.name
    raise ValueError(f"signal {signal}: expected in a message of the DBC, found in none")


DIAG_FUNCTIONAL, DIAG_PHYSICAL, DIAG_RESPONSE = "DIAG_FunctionalRequest", "DIAG_TCU_PhysRequest", "DIAG_TCU_Response"


XCP_COMMAND, XCP_RESPONSE = "XCP_TCU_Command", "XCP_TCU_Response"


def is_diagnostic(message) -> bool:
    """A message of an event-driven channel whose payload is packets, not signals: ISO-TP
    diagnostics (DBC attribute DiagRequest/DiagResponse, frames up to 8 bytes) or XCP on CAN
    (XcpChannel: CTOs and DTOs of any length the message allows)."""
    attrs = message.dbc.attributes if message.dbc is not None else {}
    return any(a in attrs and attrs[a].value in (1, "Yes") for a in ("DiagRequest", "DiagResponse", "XcpChannel"))


def is_xcp(message) -> bool:
    attrs = message.dbc.attributes if message.dbc is not None else {}
    return "XcpChannel" in attrs and attrs["XcpChannel"].value in (1, "Yes")


def xcp_ids(db=None) -> frozenset[int]:
    return frozenset(m.frame_id for m in (db or load_database()).messages if is_xcp(m))


def diagnostic_ids(db=None) -> frozenset[int]:
    return frozenset(m.frame_id for m in (db or load_database()).messages if is_diagnostic(m))
