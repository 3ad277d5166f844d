"""Bus profiles: one message set (a DBC in dbc/) and the bus it is made for.

Message and signal names are the same in every profile: they are the contract that traces
and outside tools rely on. IDs, layouts, lengths and periods may differ, and a message may
be merged into another (fd-secoc: PLANT_Time's signals travel in PLANT_Truth). Everything a
node derives from the message set (what it sends when, timeouts, E2E, SecOC, FD) comes from
the profile's DBC; this table adds only what a DBC cannot say: the bus's bit rates, the
load limit the profile is held to, and the TCU's lockstep step marker.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cantools.database.can import Database

from . import load_database

__all__ = ["BusProfile", "PROFILES", "DEFAULT_PROFILE", "get_profile", "profile_names", "add_profile_argument"]

_HERE = Path(__file__).parent


@dataclass(frozen=True)
class BusProfile:
    name: str
    dbc_file: str
    nominal_bitrate_bps: int
    data_bitrate_bps: int | None  # CAN FD data phase (bit-rate switch); None: classic CAN
    load_limit: float             # worst-case load this profile is held to (tcu-hil busload)
    # lockstep: the TCU frame sent last in each of its steps; the plant steps on it
    step_marker: str
    summary: str
    # realtime: the TCU ticks this long after PLANT_Speeds arrives (its --phase-us default),
    # late enough that the idle time has taken, and checked, the step's frames it uses
    tcu_phase_us: float = 200.0

    @property
    def fd(self) -> bool:
        return self.data_bitrate_bps is not None

    @property
    def dbc_path(self) -> Path:
        return _HERE / self.dbc_file

    def database(self) -> Database:
        return load_database(self.dbc_path)

    @property
    def secured(self) -> bool:
        """Whether the profile's message set has SecOC-secured messages (nodes need a key)."""
        from .secoc import secoc_spec_of
        return any(secoc_spec_of(m) is not None for m in self.database().messages)

    @property
    def marker_is_command(self) -> bool:
        """Lockstep: the TCU's step marker is its command (sent last in each step)."""
        return self.step_marker == "TCU_ValveCmd"

    def can_bus_options(self) -> dict:
        """The FD settings to hand to ``can.Bus``, as python-can names them (interfaces that
        do not take a setting ignore it or refuse it with their own message)."""
        if not self.fd:
            return {}
        return {"fd": True, "data_bitrate": self.data_bitrate_bps}


PROFILES: dict[str, BusProfile] = {p.name: p for p in (
    BusProfile("classic-1m", "tcu_hil.dbc", 1_000_000, None, 0.70, "TCU_Debug",
               "classic CAN at 1 Mbit/s, every frame every millisecond"),
    BusProfile("classic-500k", "tcu_hil_classic500k.dbc", 500_000, None, 0.70, "TCU_ValveCmd",
               "classic CAN at 500 kbit/s; control frames at 1 ms, review frames at 10 ms"),
    BusProfile("fd-secoc", "tcu_hil_fd_secoc.dbc", 500_000, 2_000_000, 0.50, "TCU_ValveCmd",
               "CAN FD 500 kbit/s / 2 Mbit/s (BRS); control frames with E2E and SecOC (recommended)",
               # the time rides on PLANT_Truth, sent after PLANT_Speeds; at 200 us one tick in
               # ten received (and MAC-checked) a frame of the step itself
               tcu_phase_us=300.0),
)}
DEFAULT_PROFILE = "classic-1m"


def profile_names() -> tuple[str, ...]:
    return tuple(PROFILES)


def add_profile_argument(parser, *, default: str | None = DEFAULT_PROFILE, none_means: str = "told from the input",
                         extra_help: str = "") -> None:
    """``--bus-profile NAME``, the same on every command (default None: `none_means`)."""
    told = f"default {default}" if default else f"default: {none_means}"
    parser.add_argument("--bus-profile", default=default, choices=profile_names(), metavar="NAME",
                        help=f"message set and bus ({', '.join(profile_names())}; {told}){extra_help}")


def get_profile(name: str | BusProfile | None = None) -> BusProfile:
    """The profile called `name` (default: classic-1m); ValueError naming the known ones."""
    if isinstance(name, BusProfile):
        return name
    try:
        return PROFILES[name or DEFAULT_PROFILE]
    except KeyError:
        raise ValueError(f"bus profile {name!r}: expected one of {', '.join(PROFILES)}") from None
