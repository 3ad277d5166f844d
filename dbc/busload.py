"""Bus load of a DBC from its frame lengths and GenMsgCycleTime, with worst-case bit stuffing.

Classic CAN, worst-case length of a frame with s data bytes (Davis, Burns, Bril, Lukkien,
"Controller Area Network (CAN) schedulability analysis: Refuted, revisited and revised",
Real-Time Systems 35 (2007), eq. 3):

    C = g + 8 s + 13 + floor((g + 8 s - 1) / 4)   bits,   g = 34 (11-bit ID) or 54 (29-bit ID)

g + 8s bits (SOF .. CRC) are subject to stuffing; 13 = CRC delimiter, ACK, EOF (10) plus the
3-bit inter-frame space, which occupies the bus too. For an 11-bit ID that is
8s + 47 + floor((34 + 8s - 1) / 4): 135 bits for 8 bytes (132 without the inter-frame space).

CAN FD with bit-rate switch (ISO 11898-1:2015, 11-bit ID, n data bytes after DLC rounding),
counted field by field, conservatively:

* nominal (arbitration) bit rate: SOF, ID (11), RRS, IDE, FDF, res, BRS = 17 bits, their
  worst-case dynamic stuff bits floor((17 - 1) / 4) = 4, and the tail CRC delimiter, ACK,
  ACK delimiter, EOF (7) and inter-frame space (3) = 13: 34 bits (the switch back happens at
  the CRC delimiter's sample point; all of it is counted at the slow rate);
* data bit rate: ESI + DLC + data = 5 + 8n bits with ceil((5 + 8n) / 4) dynamic stuff bits
  (a stuff bit may fall at once: the run can start in the arbitration field), the stuff
  count (4), the CRC (17 bits up to 16 bytes, 21 above) and its fixed stuff bits,
  ceil((4 + CRC) / 4): 6 for CRC-17, 7 for CRC-21.

A 12-byte FD frame is then 34 nominal + 154 data bits: 145 µs at 500 kbit/s / 2 Mbit/s.
Classic frames on an FD bus (diagnostics) run at the nominal rate throughout.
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
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

__all__ = [
    "BITRATES", "CONTROL_LIMIT", "CONTROL_LIMIT_BITRATE", "FD_LENGTHS", "MessageLoad", "BusLoad",
    "frame_bits", "fd_frame_bits", "message_load", "control_set", "bus_load", "daq_dto_lengths", "daq_dto_loads",
]


def frame_bits(dlc: int, extended: bool = False, include_ifs: bool = True) -> int:
    """Worst-case bits on the wire of one classic CAN data frame of `dlc` bytes (see module doc)."""
    if isinstance(dlc, bool) or not isinstance(dlc, int) or not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC: expected 0..8 bytes, got {dlc!r}")
    g = 54 if extended else 34
    bits = g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4
    return bits if include_ifs else bits - 3


def fd_frame_bits(length: int) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of one CAN FD frame with bit-rate switch, 11-bit ID,
    `length` data bytes (0..8, 12, 16, 20, 24, 32, 48 or 64), worst case (see module doc)."""
    if isinstance(length, bool) or length not in FD_LENGTHS:
        raise ValueError(f"CAN FD length: expected one of {', '.join(map(str, FD_LENGTHS))} bytes, got {length!r}")
    stuffable = 5 + 8 * length
    crc = 17 if length <= 16 else 21
    data = stuffable + -(-stuffable // 4) + 4 + crc + -(-(4 + crc) // 4)
    return 17 + (17 - 1) // 4 + 13, data


@dataclass(frozen=True)
class MessageLoad:
    name: str
    frame_id: int
    dlc: int
    cycle_time_ms: int | None  # None: no GenMsgCycleTime (not cyclic; not counted)
    frame_bits: int            # classic: all bits; FD: the nominal-rate part
    data_bits: int = 0         # FD: the bits at the data bit rate
    fd: bool = False

    @property
    def bits_per_s(self) -> float:
        return 0.0 if not self.cycle_time_ms else (self.frame_bits + self.data_bits) * 1000.0 / self.cycle_time_ms

    def frame_time_s(self, bitrate: int, data_bitrate: int | None = None) -> float:
        if self.fd and data_bitrate is None:
            raise ValueError(f"message {self.name}: a CAN FD frame needs a data bit rate")
        return self.frame_bits / bitrate + (self.data_bits / data_bitrate if self.data_bits else 0.0)

    def load(self, bitrate: int, data_bitrate: int | None = None) -> float:
        """Fraction of the bus (1.0 = full) at `bitrate` bit/s (FD: and the data phase's rate)."""
        if not self.cycle_time_ms:
            return 0.0
        return self.frame_time_s(bitrate, data_bitrate) * 1000.0 / self.cycle_time_ms


def message_load(message: Message) -> MessageLoad:
    if message.is_fd:
        if message.is_extended_frame:
            raise ValueError(f"message {message.name}: 29-bit CAN FD frames are not counted here")
        nominal, data = fd_frame_bits(message.length)
        return MessageLoad(message.name, message.frame_id, message.length, message.cycle_time or None,
                           nominal, data, True)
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
    def fd(self) -> bool:
        return any(m.fd for m in self.messages)

    @property
    def control_bits_per_s(self) -> float:
        return self._bits(self.control_names)

    @property
    def total_bits_per_s(self) -> float:
        return self._bits()

    def control_load(self, bitrate: int, data_bitrate: int | None = None) -> float:
        return sum(m.load(bitrate, data_bitrate) for m in self.messages if m.name in self.control_names)

    def total_load(self, bitrate: int, data_bitrate: int | None = None) -> float:
        return sum(m.load(bitrate, data_bitrate) for m in self.messages)

    @property
    def control_ok(self) -> bool:
        return self.fd or self.control_load(CONTROL_LIMIT_BITRATE) < CONTROL_LIMIT


def control_set(db: Database) -> tuple[str, ...]:
    """Names in the control set present in `db`: PLANT_Speeds, TCU_ValveCmd and all 10 ms frames."""
    return tuple(m.name for m in db.messages
                 if m.name in CONTROL_1MS or m.cycle_time == CONTROL_PERIOD_MS and m.name in _CONTROL_10MS)


# the control set's 10 ms frames (a profile may decimate review frames to 10 ms: not control)
_CONTROL_10MS = ("PLANT_Powertrain", "DRIVER_Demand", "TCU_Status")


def bus_load(db: Database, extra: tuple[MessageLoad, ...] = ()) -> BusLoad:
    """``extra``: frames the DBC cannot time (e.g. an XCP DAQ list's DTOs, daq_dto_loads)."""
    rows = tuple(sorted((message_load(m) for m in db.messages), key=lambda r: r.frame_id)) + tuple(extra)
    return BusLoad(rows, control_set(db))


# --- XCP DAQ lists (docs/xcp.md) ----------------------------------------------------------
DAQ_HEADER_FIRST, DAQ_HEADER = 1 + 4, 1  # absolute PID + 4-byte timestamp in the first ODT


def daq_dto_lengths(data_bytes: int, max_dto: int) -> list[int]:
    """The payload lengths of the DTOs one DAQ event makes of ``data_bytes`` of measurements
    (entries split over ODTs at any byte, as contiguous variables are): the first with the PID
    and timestamp, the others with the PID."""
    if data_bytes < 0 or max_dto < DAQ_HEADER_FIRST + 1:
        raise ValueError(f"DAQ list: expected data bytes >= 0 and MAX_DTO > {DAQ_HEADER_FIRST}, "
                         f"got {data_bytes} and {max_dto}")
    first = min(data_bytes, max_dto - DAQ_HEADER_FIRST)
    out, left = [DAQ_HEADER_FIRST + first], data_bytes - first
    while left > 0:
        n = min(left, max_dto - DAQ_HEADER)
        out.append(DAQ_HEADER + n)
        left -= n
    return out


def daq_dto_loads(data_bytes: int, *, fd: bool, frame_id: int = 0x7F1, period_ms: int = 1,
                  name: str = "XCP DAQ") -> tuple[MessageLoad, ...]:
    """The DTOs of one DAQ list as bus-load rows (classic: up to 8 bytes each; FD: up to 64,
    each padded to its FD length)."""
    rows = []
    for i, n in enumerate(daq_dto_lengths(data_bytes, 64 if fd else 8)):
        if fd:
            length = next(x for x in FD_LENGTHS if x >= n)
            nominal, data = fd_frame_bits(length)
            rows.append(MessageLoad(f"{name} DTO {i}", frame_id, length, period_ms, nominal, data, True))
        else:
            rows.append(MessageLoad(f"{name} DTO {i}", frame_id, n, period_ms, frame_bits(n)))
    return tuple(rows)
