"""AUTOSAR E2E profile 2 as used on this bus (docs/message-set.md).

Layout: byte 0 = CRC-8/AUTOSAR (poly 0x2F) over bytes 1..n-1 followed by the one-byte data ID,
exactly ``cantools.autosar.compute_profile2_crc(payload, data_id)``; byte 1 low nibble = alive
counter 0..15. ``profile2_crc`` computes that same CRC from a byte table: cantools' helper runs
crccheck's bit loop, ~8 us a frame, and the 1 ms loop protects or checks two or three frames a
tick (tests/test_e2e.py checks the two equal for every data ID). Each message has a single data ID, the DBC message attribute ``E2EDataID``
(cantools only fills ``Message.autosar.e2e`` from ARXML, so the DBC attribute is read here).

Receiver policy (``E2EMonitor``), decided here and relied on by tcu/ and plant_emulator/:

* A frame with a bad CRC is dropped and counted (``crc_errors``). Its counter is not trusted.
  It may have been a corrupted frame of the sequence (the next intact one is then
  reference + 2) or an extra frame from elsewhere (next: reference + 1); after CRC errors
  both are accepted, so neither case drops a good frame as well.
* The first intact frame ever is accepted: there is no reference to judge a jump against.
* An intact frame whose counter is not the next in sequence (mod 16) — a lost, repeated,
  reordered or replayed frame — is dropped and counted (``counter_errors``). The monitor keeps
  its reference and also remembers the dropped frame's counter: the next frame in sequence
  after either is accepted. A lost frame costs one more frame (resynchronization, as the
  sender's sequence moved on); a stale or replayed frame from another node costs none.
* Timeout: no accepted frame for more than ``timeout_periods`` cycle times, with half a cycle
  time of tolerance (``SAMPLING_TOLERANCE_PERIODS``): a receiver that looks once a period
  sees a frame's arrival only at its next look, so "3 periods" reads as 3.0 or 3.0002 by its
  own jitter. With 1 ms frames and N = 3 the timeout is then always detected at the 4th
  period, and a sender late by up to 2.5 periods (a VM stall) is not yet timed out; three
  frames lost in a row still are. Time is always passed in. Before the
  first accepted frame the deadline runs from ``start_s``; if that is None too, the monitor
  reports timed out (no data yet) without counting a timeout. ``timeouts`` counts transitions
  into the timed-out state; a timeout does not reset the counter reference, so the first
  frame after a gap is judged like any other (a jump is dropped, the next one accepted).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from cantools.database.can import Message

E2E_ATTRIBUTE = "E2EDataID"
COUNTER_MODULO = 16
# Timeout tolerance, in cycle times (see the module doc).
SAMPLING_TOLERANCE_PERIODS = 0.5

__all__ = [
    "COUNTER_MODULO",
    "SAMPLING_TOLERANCE_PERIODS",
    "E2E_ATTRIBUTE",
    "E2EMonitor",
    "E2EProtector",
    "E2EStatus",
    "data_id_of",
    "is_protected",
    "profile2_crc",
]


class E2EStatus(str, enum.Enum):
    """Verdict on one received frame. Only OK frames may be used."""

    OK = "ok"
    CRC_ERROR = "crc_error"
    COUNTER_ERROR = "counter_error"


def _crc8_table(poly: int = 0x2F) -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


_CRC8H2F = _crc8_table()


def profile2_crc(payload: bytes, data_id: int) -> int:
    """CRC-8/AUTOSAR (0x2F, init and xor-out 0xFF) over payload[1:] + data_id: the value of
    cantools.autosar.compute_profile2_crc(payload, data_id) for payloads of 2+ bytes."""
    t = _CRC8H2F
    crc = 0xFF
    for b in payload[1:]:
        crc = t[crc ^ b]
    return t[crc ^ data_id] ^ 0xFF


def data_id_of(message: Message) -> int | None:
    """The message's E2E data ID from the DBC attribute, or None if it is not protected."""
    attributes = message.dbc.attributes if message.dbc is not None else {}
    attribute = attributes.get(E2E_ATTRIBUTE)
    if attribute is None:
        return None
    value = attribute.value
    if not isinstance(value, int) or not 0 <= value <= 255:
        raise ValueError(
            f"message {message.name}: {E2E_ATTRIBUTE} must be an integer 0..255, got {value!r}")
    return value


def is_protected(message: Message) -> bool:
    return data_id_of(message) is not None


def _check_data_id(data_id: int) -> int:
    if isinstance(data_id, bool) or not isinstance(data_id, int) or not 0 <= data_id <= 255:
        raise ValueError(f"E2E data ID: expected an integer 0..255, got {data_id!r}")
    return data_id


class E2EProtector:
    """Sender side for one message: writes counter and CRC, then advances the counter."""

    def __init__(self, data_id: int, counter: int = 0, name: str = "") -> None:
        self.data_id = _check_data_id(data_id)
        if not isinstance(counter, int) or not 0 <= counter < COUNTER_MODULO:
            raise ValueError(f"E2E alive counter: expected 0..15, got {counter!r}")
        self.counter = counter
        self.name = name

    @classmethod
    def for_message(cls, message: Message) -> "E2EProtector":
        data_id = data_id_of(message)
        if data_id is None:
            raise ValueError(f"message {message.name}: not E2E protected (no {E2E_ATTRIBUTE})")
        return cls(data_id, name=message.name)

    def protect(self, payload: bytes) -> bytes:
        """Return payload with the current counter in byte 1's low nibble and the CRC in byte 0."""
        if len(payload) < 2:
            raise ValueError(
                f"E2E protect {self.name or 'payload'}: expected at least 2 bytes, got {len(payload)}")
        data = bytearray(payload)
        data[1] = (data[1] & 0xF0) | self.counter
        data[0] = profile2_crc(data, self.data_id)
        self.counter = (self.counter + 1) % COUNTER_MODULO
        return bytes(data)


@dataclass
class _Counts:
    received: int = 0
    valid: int = 0
    crc_errors: int = 0
    counter_errors: int = 0
    timeouts: int = 0


def _follows(reference: int, crc_errors_since: int, counter: int) -> bool:
    """counter is reference + 1, or reference + 2 after a bad-CRC frame (mod 16)."""
    return (counter - reference - 1) % COUNTER_MODULO <= min(crc_errors_since, 1)


class E2EMonitor:
    """Receiver side for one message: CRC, alive counter and timeout (policy in module doc)."""

    def __init__(self, data_id: int, cycle_time_s: float, timeout_periods: int = 3,
                 start_s: float | None = None, name: str = "") -> None:
        self.data_id = _check_data_id(data_id)
        if not (isinstance(cycle_time_s, (int, float)) and math.isfinite(cycle_time_s)
                and cycle_time_s > 0):
            raise ValueError(f"E2E monitor {name}: cycle time must be > 0 s, got {cycle_time_s!r}")
        if isinstance(timeout_periods, bool) or not isinstance(timeout_periods, int) \
                or timeout_periods < 1:
            raise ValueError(
                f"E2E monitor {name}: timeout_periods must be an integer >= 1, got {timeout_periods!r}")
        self.name = name
        self.cycle_time_s = float(cycle_time_s)
        self.timeout_periods = timeout_periods
        self.timeout_s = timeout_periods * self.cycle_time_s
        self.tolerance_s = SAMPLING_TOLERANCE_PERIODS * self.cycle_time_s
        self._counts = _Counts()
        self.timeouts_at_s: list[float] = []
        self.reset(start_s)

    @classmethod
    def for_message(cls, message: Message, timeout_periods: int = 3,
                    start_s: float | None = None) -> "E2EMonitor":
        data_id = data_id_of(message)
        if data_id is None:
            raise ValueError(f"message {message.name}: not E2E protected (no {E2E_ATTRIBUTE})")
        if not message.cycle_time:
            raise ValueError(f"message {message.name}: needs GenMsgCycleTime for a timeout, got none")
        return cls(data_id, message.cycle_time / 1000.0, timeout_periods, start_s, message.name)

    def reset(self, start_s: float | None = None) -> None:
        """Forget counter reference and last frame time (counts are kept)."""
        self._reference: int | None = None  # counter of the last accepted frame
        self._crc_since_reference = 0       # bad-CRC frames seen after it
        self._pending: int | None = None    # counter of the last intact frame dropped after it
        self._crc_since_pending = 0
        self._last_valid_s: float | None = None
        self._start_s = start_s
        self._timed_out = False

    # counts, read-only
    received = property(lambda self: self._counts.received)
    valid = property(lambda self: self._counts.valid)
    crc_errors = property(lambda self: self._counts.crc_errors)
    counter_errors = property(lambda self: self._counts.counter_errors)
    timeouts = property(lambda self: self._counts.timeouts)

    @property
    def last_valid_s(self) -> float | None:
        return self._last_valid_s

    def counts(self) -> dict[str, int]:
        return dict(vars(self._counts))

    def check(self, payload: bytes, now_s: float) -> E2EStatus:
        """Judge one received frame at time now_s; only E2EStatus.OK frames may be used."""
        self._update_timeout(now_s)
        c = self._counts
        c.received += 1
        if len(payload) < 2 or profile2_crc(payload, self.data_id) != payload[0]:
            c.crc_errors += 1
            self._crc_since_reference += 1
            self._crc_since_pending += 1
            return E2EStatus.CRC_ERROR
        counter = payload[1] & 0x0F
        if not (self._reference is None
                or _follows(self._reference, self._crc_since_reference, counter)
                or self._pending is not None and _follows(self._pending, self._crc_since_pending, counter)):
            c.counter_errors += 1  # dropped; a resynchronization candidate
            self._pending, self._crc_since_pending = counter, 0
            return E2EStatus.COUNTER_ERROR
        self._reference, self._crc_since_reference = counter, 0
        self._pending, self._crc_since_pending = None, 0
        c.valid += 1
        self._last_valid_s = now_s
        self._timed_out = False
        return E2EStatus.OK

    def is_timed_out(self, now_s: float) -> bool:
        self._update_timeout(now_s)
        return self._timed_out or self._deadline_base() is None

    def _deadline_base(self) -> float | None:
        return self._last_valid_s if self._last_valid_s is not None else self._start_s

    def _update_timeout(self, now_s: float) -> None:
        base = self._deadline_base()
        if base is None or self._timed_out:
            return
        if now_s - base > self.timeout_s + self.tolerance_s:
            self._timed_out = True
            self._counts.timeouts += 1
            if len(self.timeouts_at_s) < 20:  # when (the deadline that passed), for the report
                self.timeouts_at_s.append(round(base + self.timeout_s, 6))
