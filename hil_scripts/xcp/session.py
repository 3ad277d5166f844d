"""A calibration session against the TCU with pyxcp as the master: connect and check the
EPK, fetch the A2L over GET_ID type 4, unlock, read and write named objects, switch pages,
measure a DAQ list with pyxcp's own DAQ processor. The commands of `tcu-hil xcp` and of a
`tcu-hil run --xcp SCRIPT` are these methods (hil_scripts.xcp.script)."""
from __future__ import annotations

import logging
import threading
import time

from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
from pyxcp.master.errorhandler import SystemExit as PyxcpSystemExit, UnrecoverableError
from pyxcp.types import XcpGetIdType

from tcu.xcp.daq import EVENTS
from tcu.xcp.memory_map import MemoryMap

from .master import read_entry, unlock, write_entry

__all__ = ["Session", "DaqCollector", "PYXCP_TYPES", "XcpRefused", "losses"]

PYXCP_TYPES = {"UBYTE": "U8", "SWORD": "I16", "UWORD": "U16", "ULONG": "U32", "SLONG": "I32", "FLOAT32_IEEE": "F32"}
PAGES = {"reference": 0, "working": 1}
PAGE_MODES = {"ecu": 0x01, "xcp": 0x02, "all": 0x83}


class XcpRefused(Exception):
    """The slave answered with an error packet (pyxcp's error handler gave up on it)."""


def _call(fn, *a):
    """pyxcp's error handler raises its own SystemExit (an Exception) for an error it will not
    retry, e.g. ERR_OUT_OF_RANGE: the slave refused."""
    try:
        return fn(*a)
    except (PyxcpSystemExit, UnrecoverableError) as exc:
        raise XcpRefused(str(getattr(exc, "error_code", None) or exc).split("\n")[0]) from None
    except NotImplementedError as exc:  # pyxcp's answer to ERR_ACCESS_LOCKED: a pre-action it lacks
        if "UNLOCK" not in str(exc):
            raise
        raise XcpRefused("ERR_ACCESS_LOCKED (unlock first)") from None


class DaqCollector(DaqOnlinePolicy):
    """pyxcp's on-line DAQ policy, keeping every sample: (slave timestamp ns, raw values)."""

    def __init__(self, daq_lists) -> None:
        # a logger of our own: else pyxcp's DaqProcessor looks for its application, and makes
        # one from sys.argv when there is none yet
        super().__init__(daq_lists, logger=logging.getLogger("tcu_hil.xcp.daq"))
        self.pid_off = False  # what it reads from the application's config otherwise
        self.samples: list[tuple[int, int, list]] = []
        self.lock = threading.Lock()

    def initialize(self):
        pass

    def finalize(self):
        pass

    def on_daq_list(self, daq_list: int, timestamp0: int, timestamp1: int, payload: list):
        with self.lock:
            self.samples.append((timestamp0, timestamp1, list(payload)))


class Session:
    def __init__(self, master, mmap: MemoryMap, policy: DaqCollector | None = None) -> None:
        self.x, self.map, self.policy = master, mmap, policy
        self.daq_names: list[str] = []
        self.daq_t0_s, self.daq_period_s = 0.0, 1e-3

    # --- session ------------------------------------------------------------------------
    def connect(self) -> dict:
        r = self.x.connect()
        epk = self.x.identifier(XcpGetIdType.EPK)
        return {"max_cto": r.maxCto, "max_dto": r.maxDto, "epk": epk, "epk_matches": epk == self.map.epk}

    def fetch_a2l(self) -> str:
        # a refusal is the line's result, not the end of the script (under TCG an UPLOAD of
        # the A2L was answered ERR_ACCESS_DENIED and the master died with pyxcp's SystemExit)
        return _call(self.x.identifier, XcpGetIdType.FILE_TO_UPLOAD)

    def unlock(self) -> dict:
        return unlock(self.x)

    # --- calibration --------------------------------------------------------------------
    def read(self, name: str) -> tuple:
        e = self.map.find(name)
        return e, _call(read_entry, self.x, e)

    def write(self, name: str, values) -> tuple:
        e = self.map.find(name)
        _call(write_entry, self.x, e, values)
        return e, _call(read_entry, self.x, e)

    def set_page(self, which: str, page: str) -> None:
        if which not in PAGE_MODES or page not in PAGES:
            raise ValueError(f"page {which} {page}: expected ecu|xcp|all and reference|working")
        _call(self.x.setCalPage, PAGE_MODES[which], 0, PAGES[page])

    def pages(self) -> dict:
        return {"ecu": _call(self.x.getCalPage, 0x01, 0), "xcp": _call(self.x.getCalPage, 0x02, 0)}

    # --- measurement --------------------------------------------------------------------
    def sim_time_s(self) -> float:
        """The TCU's step count (measurement 'tick') as time: its clock in s."""
        return _call(read_entry, self.x, self.map.find("tick"))[0] * 1e-3

    def _daq_time_s(self) -> float:
        """The TCU's clock from the running DAQ list (no command): the tick read at its start
        plus the newest sample's slave timestamp (pyxcp counts those from the first sample)."""
        with self.policy.lock:
            last = self.policy.samples[-1][1] if self.policy.samples else 0
        return self.daq_t0_s + last * 1e-9

    def wait_until(self, t_s: float, timeout_s: float = 120.0) -> float:
        """Until the TCU's clock reaches t_s: from the running DAQ list's ticks, else polled
        (SHORT_UPLOAD of 'tick' every 5 ms). Gives up when the clock has not moved for
        ``timeout_s`` of wall time: a bound on the whole wait stopped a lockstep run's master
        under TCG, where the TCU steps ~10 times a wall second (2 s of its clock: 200 s)."""
        clock = self._daq_time_s if self.daq_names else self.sim_time_s
        last, end = clock(), time.monotonic() + timeout_s
        while (now := clock()) < t_s:
            if now != last:
                last, end = now, time.monotonic() + timeout_s
            elif time.monotonic() > end:
                raise TimeoutError(f"wait {t_s:g}: the TCU's clock stopped at {now:g} s for {timeout_s:g} s")
            time.sleep(0.005)
        return now

    def daq_start(self, names, event: str = "1ms") -> None:
        """Configure and start one DAQ list (pyxcp's DaqProcessor: FREE_DAQ, ALLOC_*, WRITE_DAQ,
        SET_DAQ_LIST_MODE, START_STOP_*). Losses are counted on the DTOs' slave timestamps."""
        ev = next((i for i, e in enumerate(EVENTS) if e[0] == event), None)
        if ev is None:
            raise ValueError(f"--event {event}: expected one of {', '.join(e[0] for e in EVENTS)}")
        entries = [self.map.find(n) for n in names]
        if any(e.kind != "MEASUREMENT" for e in entries):
            bad = next(e.name for e in entries if e.kind != "MEASUREMENT")
            raise ValueError(f"daq {bad}: a characteristic; expected a MEASUREMENT")
        self.daq_names = [e.name for e in entries]
        self.daq_period_s = EVENTS[ev][1] * 1e-3
        dl = DaqList(name="tcu", event_num=ev, stim=False, enable_timestamps=True, priority=0, prescaler=1,
                     measurements=[(e.name, e.address, 0, PYXCP_TYPES[e.dtype]) for e in entries])
        self.policy.daq_lists, self.policy.is_predefined = [dl], [False]
        with self.policy.lock:
            self.policy.samples.clear()
        _call(self.policy.setup)
        self.daq_t0_s = self.sim_time_s()
        _call(self.policy.start)

    def daq_stop(self) -> dict:
        """Stop the list; the samples as physical values per name, the slave's timestamps in s."""
        _call(self.policy.stop)
        time.sleep(0.05)
        names, self.daq_names = self.daq_names, []
        with self.policy.lock:
            samples = list(self.policy.samples)
        # the payload's order is the list's headers' (pyxcp packs the ODTs in its own order)
        entries = [self.map.find(h[0]) for h in self.policy.daq_lists[0].headers]
        raw = {e.name: [s[2][i] for s in samples] for i, e in enumerate(entries)}
        cols = {e.name: [v * e.factor if e.dtype != "FLOAT32_IEEE" else v for v in raw[e.name]] for e in entries}
        return {"names": names, "period_s": self.daq_period_s, "values": cols, "raw": raw,
                "timestamps_s": [s[1] * 1e-9 for s in samples], "entries": entries}


def losses(timestamps_s, period_s: float = 1e-3) -> int:
    """Samples missing from a list on an event of ``period_s``, from the slave's timestamps."""
    t = [round(v / period_s) for v in timestamps_s]
    return sum(max(0, b - a - 1) for a, b in zip(t, t[1:]))

