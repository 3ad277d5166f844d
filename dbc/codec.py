"""Encode/decode of the tcu-hil messages by name, through cantools and the DBC only.

No I/O and no clock: ``decode`` takes the receive time as an argument. One ``Codec`` per
process holds the E2E state (a protector per protected message it sends, a monitor per
protected message it receives) and the error counts.

Robustness rules for the 1 ms loop:

* ``encode`` clips a value outside its signal's DBC range [minimum, maximum] to that range and
  counts it (``clipped_values``, per signal in ``clipped_by_signal``) instead of raising: a
  saturated command is better than a dead loop. A missing or unknown signal name, or a
  non-finite value, is a programming error and raises ValueError naming it.
* ``decode`` never raises on bus input: an unknown ID returns None (``unknown_frames``); a
  frame of the wrong length or one cantools cannot decode returns None
  (``malformed_frames``). For a protected message the result carries the E2E verdict;
  frames that fail it still carry their signals (for review) but ``valid`` is False and the
  caller must drop them.
"""
from __future__ import annotations

from collections import Counter
from time import perf_counter_ns
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple

import can
from cantools.database.can import Database, Message

from . import load_database
from .e2e import E2EMonitor, E2EProtector, E2EStatus, data_id_of
from .secoc import Authenticator, SecOCSender, SecOCSpec, SecOCStatus, SecOCVerifier, secoc_spec_of

__all__ = ["Codec", "Decoded", "crc_signal", "counter_signal", "bitrate_switch_of"]


def crc_signal(message_name: str) -> str:
    return f"{message_name}_CRC"


def counter_signal(message_name: str) -> str:
    return f"{message_name}_Counter"


class Decoded(NamedTuple):
    """One decoded frame: physical signal values and the E2E verdict (None: not protected).
    (A named tuple: one is made for each frame a node uses, 3-4 a millisecond.)"""

    name: str
    signals: dict[str, Any]
    e2e: E2EStatus | None = None
    secoc: SecOCStatus | None = None
    freshness: int | None = None  # SecOC: the full freshness value of an authentic frame

    @property
    def valid(self) -> bool:
        """True if the frame may be used (unprotected, or its E2E and SecOC checks passed).
        A secured frame decoded without a key (NO_KEY: the review of a trace) counts as valid
        on its E2E check alone; a node has a key, and dbc.node.frame_io drops anything not OK."""
        return (self.e2e is None or self.e2e is E2EStatus.OK) and \
            (self.secoc is None or self.secoc is SecOCStatus.OK or self.secoc is SecOCStatus.NO_KEY)


@dataclass(frozen=True)
class _Spec:
    message: Message
    data_id: int | None
    limits: dict[str, tuple[float | None, float | None]]  # user signals -> (min, max)
    e2e_signals: tuple[str, ...] = field(default=())
    choices: dict[str, frozenset[str]] = field(default_factory=dict)  # signal -> value names
    # the hot path's view of the same: (signal, min, max, value names or None) in DBC order
    fields: tuple = field(default=())
    user_keys: frozenset = field(default=frozenset())
    secoc: SecOCSpec | None = None
    brs: bool = False
    packer: _Packer | None = None


class _Packer(NamedTuple):
    """A message's payload from physical values, and back: cantools' own bit layout with the
    linear scaling done here. Message.encode's per-call dispatch, checks and copies were a
    third of a node's encode time, and a node encodes 2-4 frames a millisecond. A message
    whose signals are all little-endian integers (every message of the shipped profiles) is
    packed and unpacked with shifts of one integer; any other through the compiled bitstruct
    formats of cantools' codec (tests/test_dbc_codec.py: the same bytes and values as
    cantools)."""

    signals: tuple  # (name, offset, scale, is_float, conversion), in cantools' order
    big: Any
    little: Any
    length: int
    # little-endian integer signals: (name, offset, scale, conversion, start, mask, sign, lo, hi)
    layout: tuple | None = None

    @staticmethod
    def of(message: Message) -> _Packer | None:
        """None where Message.encode must do it (a multiplexed or container message, or a
        cantools whose codec is not laid out as this expects)."""
        codecs = getattr(message, "_codecs", None)
        try:
            if codecs is None or message.is_container or codecs["multiplexers"]:
                return None
            formats = codecs["formats"]
            sigs = tuple((sg.name, sg.conversion.offset, sg.conversion.scale, bool(sg.conversion.is_float),
                          sg.conversion) for sg in codecs["signals"])
            layout = None
            if all(sg.byte_order == "little_endian" and not sg.conversion.is_float for sg in codecs["signals"]):
                layout = tuple((sg.name, sg.conversion.offset, sg.conversion.scale, sg.conversion, sg.start,
                                (1 << sg.length) - 1, (1 << (sg.length - 1)) if sg.is_signed else 0,
                                -(1 << (sg.length - 1)) if sg.is_signed else 0,
                                (1 << (sg.length - 1)) - 1 if sg.is_signed else (1 << sg.length) - 1)
                               for sg in codecs["signals"])
            return _Packer(sigs, formats.big_endian.pack, formats.little_endian.pack, message.length, layout)
        except (KeyError, AttributeError, TypeError):
            return None

    def pack(self, values: Mapping[str, Any]) -> bytes | None:
        """The payload, as Message.encode(values, scaling=True, padding=False, strict=False)
        gives it; None for a value only cantools can map (e.g. a NamedSignalValue)."""
        if self.layout is not None:
            acc = 0
            for name, offset, scale, conversion, start, mask, _sign, lo, hi in self.layout:
                v = values[name]
                if type(v) is str:
                    r = conversion.choice_to_number(v)
                elif isinstance(v, (int, float)):
                    r = round((v - offset) / scale)
                else:
                    return None
                if not lo <= r <= hi:
                    break  # does not fit its bits: cantools' formats below refuse it as before
                acc |= (r & mask) << start
            else:
                return acc.to_bytes(self.length, "little")
        raw: dict[str, Any] = {}
        for name, offset, scale, is_float, conversion in self.signals:
            v = values[name]
            if type(v) is str:
                raw[name] = conversion.choice_to_number(v)
            elif isinstance(v, (int, float)):
                r = (v - offset) / scale
                raw[name] = r if is_float else round(r)
            else:
                return None
        packed = int.from_bytes(self.big(raw), "big") | int.from_bytes(self.little(raw), "little")
        return packed.to_bytes(self.length, "big")

    def unpack(self, data: bytes, decode_choices: bool) -> dict[str, Any]:
        """Message.decode(data, decode_choices, scaling=True) of a little-endian integer
        message (``layout``), for data of the message's length."""
        x = int.from_bytes(data, "little")
        out = {}
        for name, _offset, _scale, conversion, start, mask, sign, _lo, _hi in self.layout:
            r = (x >> start) & mask
            if r & sign:
                r -= mask + 1
            out[name] = conversion.raw_to_scaled(r, decode_choices)
        return out


class Codec:
    """Encode by message name, decode by arbitration ID, with E2E profile 2 and counts."""

    def __init__(self, db: Database | None = None, *, timeout_periods: int = 3,
                 start_s: float | None = None, decode_choices: bool = False,
                 secoc_key: bytes | None = None) -> None:
        self.db = db if db is not None else load_database()
        self.secoc_senders: dict[str, SecOCSender] = {}
        self.secoc_verifiers: dict[str, SecOCVerifier] = {}
        auth = Authenticator(secoc_key) if secoc_key is not None else None
        self.has_key = auth is not None
        self._auth = auth
        self.spent_ns = 0  # time in encode() and decode(), SecOC included (bench loop's codec part)
        self.decode_choices = decode_choices
        self.unknown_frames = 0
        self.malformed_frames = 0
        self.clipped_values = 0
        self.clipped_by_signal: Counter[str] = Counter()
        self._specs: dict[str, _Spec] = {}
        self._by_id: dict[int, _Spec] = {}
        self.protectors: dict[str, E2EProtector] = {}
        self.monitors: dict[str, E2EMonitor] = {}
        for message in self.db.messages:
            data_id = data_id_of(message)
            e2e = (crc_signal(message.name), counter_signal(message.name)) if data_id is not None else ()
            names = {s.name for s in message.signals}
            missing = [n for n in e2e if n not in names]
            if missing:
                raise ValueError(f"message {message.name}: E2E protected but has no signal {missing[0]}")
            limits = {s.name: (s.minimum, s.maximum) for s in message.signals if s.name not in e2e}
            choices = {s.name: frozenset(map(str, s.choices.values()))
                       for s in message.signals if s.choices}
            fields_ = tuple((n, lo, hi, choices.get(n)) for n, (lo, hi) in limits.items())
            sec = secoc_spec_of(message)
            brs = bitrate_switch_of(message)
            spec = _Spec(message, data_id, limits, e2e, choices, fields_, frozenset(limits), sec, brs,
                         _Packer.of(message))
            if sec is not None:
                # a frame later than the timeout is not fresh (dbc.secoc's late check)
                self.secoc_verifiers[message.name] = SecOCVerifier(sec, auth, max_late_steps=timeout_periods)
                if auth is not None:
                    self.secoc_senders[message.name] = SecOCSender(sec, auth)
            self._specs[message.name] = spec
            if not message.is_extended_frame:
                self._by_id[message.frame_id] = spec
            if data_id is not None:
                self.protectors[message.name] = E2EProtector(data_id, name=message.name)
                self.monitors[message.name] = E2EMonitor.for_message(message, timeout_periods, start_s)

    # --- lookup -------------------------------------------------------------------------
    def message(self, name: str) -> Message:
        try:
            return self._specs[name].message
        except KeyError:
            raise ValueError(f"message {name!r}: not in the DBC (known: {', '.join(self._specs)})") from None

    def frame_id(self, name: str) -> int:
        return self.message(name).frame_id

    # --- encode -------------------------------------------------------------------------
    def has(self, name: str) -> bool:
        """Whether the message set has message `name` (a profile may merge one into another)."""
        return name in self._specs

    def secured(self, name: str) -> bool:
        self.message(name)  # the error naming the known messages
        return self._specs[name].secoc is not None

    @property
    def secoc_spent_ns(self) -> int:
        """Time spent securing and verifying SecOC PDUs under this codec's key (0 without one)."""
        return self._auth.spent_ns if self._auth is not None else 0

    def encode(self, name: str, signals: Mapping[str, Any], freshness: int | None = None) -> bytes:
        """Payload for message `name` from physical values; E2E counter and CRC filled in;
        SecOC (a secured message): freshness value `freshness`, MAC under the codec's key."""
        t0 = perf_counter_ns()
        try:
            return self._encode(name, signals, freshness)
        finally:
            self.spent_ns += perf_counter_ns() - t0

    def _encode(self, name: str, signals: Mapping[str, Any], freshness: int | None) -> bytes:
        spec = self._specs.get(name)
        if spec is None:
            self.message(name)  # the error naming the known messages
        if signals.keys() != spec.user_keys:
            self._check_keys(name, spec, signals)
        data: dict[str, Any] = {}
        for sig, lo, hi, choices in spec.fields:
            value = signals[sig]
            if type(value) is not float and (isinstance(value, str) or hasattr(type(value), "name")
                                             and not isinstance(value, (int, float))):
                if str(value) not in (choices or ()):
                    raise ValueError(f"message {name}: signal {sig}: expected one of "
                                     f"{sorted(choices or ())}, got {str(value)!r}")
                data[sig] = value  # a value name; cantools maps it to the number
                continue
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"message {name}: signal {sig}: expected a number, got {value!r}") from None
            if number - number != 0.0:  # nan or +-inf
                raise ValueError(f"message {name}: signal {sig}: expected a finite number, got {value!r}")
            if lo is not None and number < lo:
                number = lo
            elif hi is not None and number > hi:
                number = hi
            else:
                data[sig] = number
                continue
            self.clipped_values += 1
            self.clipped_by_signal[sig] += 1
            data[sig] = number
        protector = self.protectors.get(name)
        if protector is not None:
            data[spec.e2e_signals[0]] = 0
            data[spec.e2e_signals[1]] = protector.counter
        try:
            # Ranges were enforced above; strict=False skips cantools' second range check.
            payload = spec.packer.pack(data) if spec.packer is not None else None
            if payload is None:
                payload = spec.message.encode(data, scaling=True, padding=False, strict=False)
        except Exception as exc:  # e.g. an unknown choice name
            raise ValueError(f"message {name}: cannot encode: {exc}") from exc
        sec = spec.secoc
        if sec is None:
            return protector.protect(payload) if protector is not None else bytes(payload)
        payload = bytes(payload[:sec.payload_length])
        if protector is not None:
            payload = protector.protect(payload)
        sender = self.secoc_senders.get(name)
        if sender is None:
            raise ValueError(f"message {name}: SecOC secured, but this node has no key")
        if freshness is None:
            raise ValueError(f"message {name}: SecOC secured, expected a freshness value, got none")
        return sender.secure(payload, freshness)

    @staticmethod
    def _check_keys(name: str, spec: _Spec, signals: Mapping[str, Any]) -> None:
        unknown = [k for k in signals if k not in spec.limits and k not in spec.e2e_signals]
        if unknown:
            raise ValueError(f"message {name}: unknown signal {unknown[0]!r} "
                             f"(expected {', '.join(spec.limits)})")
        missing = [k for k in spec.limits if k not in signals]
        if missing:
            raise ValueError(f"message {name}: signal {missing[0]} missing")

    def frame(self, name: str, signals: Mapping[str, Any], freshness: int | None = None) -> can.Message:
        """An 11-bit python-can frame for `name`, classic or FD as the DBC says (timestamp
        left to the bus)."""
        spec = self._specs.get(name)
        data = self.encode(name, signals, freshness)
        if spec.message.is_fd:
            return can.Message(arbitration_id=spec.message.frame_id, data=data, is_extended_id=False,
                               is_fd=True, bitrate_switch=spec.brs)
        return can.Message(arbitration_id=spec.message.frame_id, data=data, is_extended_id=False, is_fd=False)

    # --- decode -------------------------------------------------------------------------
    def decode(self, arbitration_id: int, data: bytes, now_s: float, values: bool = True) -> Decoded | None:
        """Decode one received 11-bit frame at time now_s; None if unknown or malformed.
        ``values=False``: the same checks and counts, but ``signals`` None: a listener that
        needs only some frames' values (the monitor) decodes those with ``signals_of``."""
        t0 = perf_counter_ns()
        try:
            return self._decode(arbitration_id, data, now_s, values)
        finally:
            self.spent_ns += perf_counter_ns() - t0

    def signals_of(self, name: str, data: bytes) -> dict[str, Any]:
        """The physical values of a frame of message ``name`` that decode(values=False) passed."""
        return self._values(self._specs[name], bytes(data))

    def _values(self, spec: _Spec, data: bytes) -> dict[str, Any]:
        packer = spec.packer
        if packer is not None and packer.layout is not None and len(data) == spec.message.length:
            return packer.unpack(data, self.decode_choices)
        return spec.message.decode(data, decode_choices=self.decode_choices, scaling=True)

    def _decode(self, arbitration_id: int, data: bytes, now_s: float, want_values: bool = True) -> Decoded | None:
        spec = self._by_id.get(arbitration_id)
        if spec is None:
            self.unknown_frames += 1
            return None
        message = spec.message
        if len(data) != message.length:
            self.malformed_frames += 1
            return None
        data = bytes(data)
        try:
            values = self._values(spec, data) if want_values else None
        except Exception:  # never let bus input raise in the loop
            self.malformed_frames += 1
            return None
        sec, fv, e2e_data = None, None, data
        if spec.secoc is not None:
            sec, fv = self.secoc_verifiers[message.name].verify(data, now_s)
            if sec is not SecOCStatus.OK and sec is not SecOCStatus.NO_KEY:
                return Decoded(message.name, values, None, sec)  # not authentic: E2E never sees it
            e2e_data = data[:spec.secoc.payload_length]
        monitor = self.monitors.get(message.name)
        verdict = monitor.check(e2e_data, now_s) if monitor is not None else None
        return Decoded(message.name, values, verdict, sec, fv)

    def decode_frame(self, frame: can.Message, now_s: float, values: bool = True) -> Decoded | None:
        """Like decode() for a python-can frame; extended, remote and error frames are not
        ours, and neither is an FD frame of a classic message or a classic frame of an FD one."""
        if frame.is_extended_id:
            self.unknown_frames += 1
            return None
        spec = self._by_id.get(frame.arbitration_id)
        if spec is not None and bool(frame.is_fd) != spec.message.is_fd:
            self.malformed_frames += 1
            return None
        if frame.is_remote_frame or frame.is_error_frame:
            self.malformed_frames += 1
            return None
        return self.decode(frame.arbitration_id, frame.data, now_s, values)

    # --- E2E state ----------------------------------------------------------------------
    def is_timed_out(self, name: str, now_s: float) -> bool:
        """Timeout of a protected message received by this process (see dbc.e2e)."""
        self.message(name)
        try:
            return self.monitors[name].is_timed_out(now_s)
        except KeyError:
            raise ValueError(f"message {name}: not E2E protected, no timeout monitor") from None

    def counts(self) -> dict[str, Any]:
        """All counts, e.g. for a status line or the end-of-run summary."""
        return {
            "unknown_frames": self.unknown_frames,
            "malformed_frames": self.malformed_frames,
            "clipped_values": self.clipped_values,
            # a protected message never seen nor missed is not on this bus (DRIVER_Demand of a
            # run without --driver): not listed
            "e2e": {name: mon.counts() for name, mon in self.monitors.items() if mon.received or mon.timeouts},
            **({"secoc": {name: dict(v.counts) for name, v in self.secoc_verifiers.items()}}
               if self.secoc_verifiers else {}),
        }


def bitrate_switch_of(message: Message) -> bool:
    """CAN FD bit-rate switch from the DBC attribute CANFD_BRS (default: on for FD frames)."""
    if not message.is_fd:
        return False
    attr = (message.dbc.attributes if message.dbc is not None else {}).get("CANFD_BRS")
    return True if attr is None else str(attr.value) in ("1", "Yes")
