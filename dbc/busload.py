"""Bus load of a DBC from its frame lengths and GenMsgCycleTime, with worst-case bit stuffing.

Worst-case length of a classic CAN frame with s data bytes (Davis, Burns, Bril, Lukkien,
"Controller Area Network (CAN) schedulability analysis: Refuted, revisited and revised",
Real-Time Systems 35 (2007), eq. 3):

    C = g + 8 s + 13 + floor((g + 8 s - 1) / 4)   bits,   g = 34 (11-bit ID) or 54 (29-bit ID)

g + 8s bits (SOF .. CRC) are subject to stuffing; 13 = CRC delimiter, ACK, EOF (10) plus the
3-bit inter-frame space, which occupies the bus too. For an 11-bit ID that is
8s + 47 + floor((34 + 8s - 1) / 4): 135 bits for 8 bytes (132 without the inter-frame space).
"""
from __future__ import annotations

from dataclasses import dataclass

from cantools.database.can import Database, Message

BITRATES = (500_000, 1_000_000)
# The message-set contract (docs/message-set.md): the control set must stay under this share of a 500 kbit/s bus.
CONTROL_LIMIT = 0.60
CONTROL_LIMIT_BITRATE = 500_000
# Control set: the two 1 ms loop frames plus every 10 ms frame.
CONTROL_1MS = ("PLANT_Speeds", "TCU_ValveCmd")
CONTROL_PERIOD_MS = 10

__all__ = [
    "BITRATES", "CONTROL_LIMIT", "CONTROL_LIMIT_BITRATE", "MessageLoad", "BusLoad",
    "frame_bits", "message_load", "control_set", "bus_load",
]


def frame_bits(dlc: int, extended: bool = False, include_ifs: bool = True) -> int:
    """Worst-case bits on the wire of one classic CAN data frame of `dlc` bytes (see module doc)."""
    if isinstance(dlc, bool) or not isinstance(dlc, int) or not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC: expected 0..8 bytes, got {dlc!r}")
    g = 54 if extended else 34
    bits = g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4
    return bits if include_ifs else bits - 3


@dataclass(frozen=True)
class MessageLoad:
    name: str
    frame_id: int
    dlc: int
    cycle_time_ms: int | None  # None: no GenMsgCycleTime (not cyclic; not counted)
    frame_bits: int

    @property
    def bits_per_s(self) -> float:
        return 0.0 if not self.cycle_time_ms else self.frame_bits * 1000.0 / self.cycle_time_ms

    def load(self, bitrate: int) -> float:
        """Fraction of the bus at `bitrate` bit/s (1.0 = full)."""
        return self.bits_per_s / bitrate


def message_load(message: Message) -> MessageLoad:
    if message.length > 8:
        raise ValueError(f"message {message.name}: classic CAN allows 8 bytes, got {message.length}")
    return MessageLoad(message.name, message.frame_id, message.length, message.cycle_time or None,
                       frame_bits(message.length, message.is_extended_frame))


@dataclass(frozen=True)
class BusLoad:
    messages: tuple[MessageLoad, ...]
    control_names: tuple[str, ...]

    def _bits(self, names=None) -> float:
        return sum(m.bits_per_s for m in self.messages if names is None or m.name in names)

    @property
    def control_bits_per_s(self) -> float:
        return self._bits(self.control_names)

    @property
    def total_bits_per_s(self) -> float:
        return self._bits()

    def control_load(self, bitrate: int) -> float:
        return self.control_bits_per_s / bitrate

    def total_load(self, bitrate: int) -> float:
        return self.total_bits_per_s / bitrate

    @property
    def control_ok(self) -> bool:
        return self.control_load(CONTROL_LIMIT_BITRATE) < CONTROL_LIMIT


def control_set(db: Database) -> tuple[str, ...]:
    """Names in the control set present in `db`: PLANT_Speeds, TCU_ValveCmd and all 10 ms frames."""
    return tuple(m.name for m in db.messages
                 if m.name in CONTROL_1MS or m.cycle_time == CONTROL_PERIOD_MS)


def bus_load(db: Database) -> BusLoad:
    rows = tuple(sorted((message_load(m) for m in db.messages), key=lambda r: r.frame_id))
    return BusLoad(rows, control_set(db))
