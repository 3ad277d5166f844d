"""The DTC memory: one entry per supported DTC with its ISO 14229-1 status byte, the freeze
frame taken at its first failure since the last clear, the operation cycle and aging. Pure:
the TCU reports a test result per monitor (``report``) at its evaluation rate; time and the
freeze-frame values are passed in. ``to_dict``/``from_dict`` are what the file store keeps.

Status bits (ISO 14229-1 annex D): 0 testFailed, 1 testFailedThisOperationCycle,
2 pendingDTC, 3 confirmedDTC, 4 testNotCompletedSinceLastClear, 5 testFailedSinceLastClear,
6 testNotCompletedThisOperationCycle; bit 7 (warningIndicatorRequested) is not supported.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DtcDef", "DTCS", "DtcMemory", "AVAILABILITY_MASK", "TF", "TFTOC", "PDTC", "CDTC", "TNCSLC", "TFSLC",
           "TNCTOC", "j2012"]

TF, TFTOC, PDTC, CDTC, TNCSLC, TFSLC, TNCTOC = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40
AVAILABILITY_MASK = 0x7F
CLEARED = TNCSLC | TNCTOC  # after a clear: no test has run yet


@dataclass(frozen=True)
class DtcDef:
    number: int  # the 3-byte ISO 14229 DTC: SAE J2012 code (2 bytes) + failure type byte
    monitor: str  # the TCU's test result that drives it (tcu.diag.monitors)
    text: str

    @property
    def code(self) -> str:
        return j2012(self.number)


def j2012(number: int) -> str:
    """'P0717' for 0x071700: the J2012 display form of a DTC's two high bytes."""
    hi = number >> 8
    return "PCBU"[hi >> 14] + f"{(hi >> 12) & 0x3}{(hi >> 8) & 0xF:X}{(hi >> 4) & 0xF:X}{hi & 0xF:X}"


# Every fault reaction of docs/faults.md that a real TCU would record (docs/diagnostics.md).
DTCS: tuple[DtcDef, ...] = (
    DtcDef(0x071700, "speeds_timeout", "Input/turbine speed sensor A: no signal (PLANT_Speeds timed out)"),
    DtcDef(0x071600, "speeds_invalid", "Input/turbine speed sensor A: range/performance (PLANT_Speeds frames "
                                       "rejected: E2E, length or value out of range)"),
    DtcDef(0xC10000, "powertrain_timeout", "Lost communication with ECM/PCM A (PLANT_Powertrain timed out)"),
    DtcDef(0xC40100, "powertrain_invalid", "Invalid data received from ECM/PCM A (PLANT_Powertrain frames rejected)"),
    DtcDef(0x078000, "shift_aborted", "Shift malfunction: the 1-2 upshift was aborted"),
    DtcDef(0x084000, "truth_timeout", "Transmission fluid pressure sensor A circuit (sf only: PLANT_Truth timed out)"),
    DtcDef(0xD30000, "secoc_failed", "Message authentication failed (a PLANT_* frame failed SecOC: MAC or "
                                     "freshness; bus profile fd-secoc)"),
    DtcDef(0xC10300, "driver_timeout", "Lost communication with gear shift control module A (DRIVER_Demand timed "
                                       "out: pedal taken as 0, gear held)"),
    DtcDef(0xC40400, "driver_invalid", "Invalid data received from gear shift control module A (DRIVER_Demand "
                                       "frames rejected: E2E, SecOC, length or value)"),
)


@dataclass(frozen=True)
class DtcPolicy:
    confirm_evaluations: int = 3  # failed evaluations in one operation cycle that confirm a DTC
    aging_cycles: int = 40  # operation cycles without a failure after which a confirmed DTC ages out


class DtcMemory:
    def __init__(self, dtcs: tuple[DtcDef, ...] = DTCS, policy: DtcPolicy = DtcPolicy()) -> None:
        self.dtcs = dtcs
        self.by_number = {d.number: d for d in dtcs}
        self.by_monitor = {d.monitor: d for d in dtcs}
        self.policy = policy
        self.status = {d.number: CLEARED for d in dtcs}
        self.snapshot: dict[int, dict] = {}
        self.fails_this_cycle = {d.number: 0 for d in dtcs}
        self.aging = {d.number: 0 for d in dtcs}
        self.occurrences = {d.number: 0 for d in dtcs}
        self.operation_cycle = 0
        self.setting_on = True  # 0x85 ControlDTCSetting
        self.changed = True  # to be written to the file store

    # --- the TCU's side ---------------------------------------------------------------
    def start_cycle(self) -> None:
        """A new operation cycle (TCU power-on or hard reset): pending is kept only where the
        last cycle failed, confirmed DTCs age, the this-cycle bits start over."""
        p = self.policy
        for n, st in self.status.items():
            failed_last = bool(st & TFTOC)
            tested_last = not st & TNCTOC
            if failed_last:
                self.aging[n] = 0
            elif tested_last:
                st &= ~PDTC
                if st & CDTC:
                    self.aging[n] += 1
                    if self.aging[n] >= p.aging_cycles:
                        st &= ~CDTC
                        self.snapshot.pop(n, None)
                        self.aging[n] = 0
            self.status[n] = (st & ~TFTOC) | TNCTOC
            self.fails_this_cycle[n] = 0
        self.operation_cycle += 1
        self.setting_on = True
        self.changed = True

    def report(self, monitor: str, failed: bool, freeze_frame) -> None:
        """One evaluation of a monitor's test. ``freeze_frame()`` gives the snapshot values (by
        DID name); it is called only at a first failure since the last clear."""
        d = self.by_monitor.get(monitor)
        if d is None or not self.setting_on:
            return
        n = d.number
        st = old = self.status[n]
        st &= ~(TNCSLC | TNCTOC)
        if failed:
            if not st & TF:
                self.occurrences[n] += 1
            pending_before = bool(st & PDTC) and not st & TFTOC
            st |= TF | TFTOC | PDTC | TFSLC
            self.fails_this_cycle[n] += 1
            if self.fails_this_cycle[n] >= self.policy.confirm_evaluations or pending_before:
                st |= CDTC
            if n not in self.snapshot:
                self.snapshot[n] = dict(freeze_frame())
        else:
            st &= ~TF
        if st != old:
            self.status[n] = st
            self.changed = True

    # --- the tester's side --------------------------------------------------------------
    def matching(self, mask: int) -> list[tuple[int, int]]:
        """(DTC, status) of the DTCs whose status has a bit of mask (0x19 0x01/0x02)."""
        m = mask & AVAILABILITY_MASK
        return [(n, st) for n, st in self.status.items() if st & m]

    def clear(self, group: int) -> bool:
        """0x14: clear all (0xFFFFFF) or one DTC; False if group is neither."""
        numbers = list(self.status) if group == 0xFFFFFF else [group] if group in self.status else None
        if numbers is None:
            return False
        for n in numbers:
            self.status[n] = CLEARED
            self.snapshot.pop(n, None)
            self.fails_this_cycle[n] = self.aging[n] = self.occurrences[n] = 0
        self.changed = True
        return True

    # --- the file store -----------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"format": "tcu-hil dtc memory 1", "operation_cycle": self.operation_cycle,
                "dtcs": {d.code: {"status": self.status[d.number], "snapshot": self.snapshot.get(d.number),
                                  "fails_this_cycle": self.fails_this_cycle[d.number],
                                  "aging": self.aging[d.number], "occurrences": self.occurrences[d.number]}
                         for d in self.dtcs}}

    def load_dict(self, data: dict) -> None:
        """Take a stored memory (to_dict); DTCs it does not know keep a cleared entry."""
        if not isinstance(data, dict) or data.get("format") != "tcu-hil dtc memory 1":
            raise ValueError("expected a 'tcu-hil dtc memory 1' record")
        self.operation_cycle = int(data.get("operation_cycle", 0))
        by_code = {d.code: d.number for d in self.dtcs}
        for code, e in (data.get("dtcs") or {}).items():
            n = by_code.get(code)
            if n is None:
                continue
            self.status[n] = int(e["status"]) & AVAILABILITY_MASK
            if e.get("snapshot"):
                self.snapshot[n] = dict(e["snapshot"])
            self.fails_this_cycle[n] = int(e.get("fails_this_cycle", 0))
            self.aging[n] = int(e.get("aging", 0))
            self.occurrences[n] = int(e.get("occurrences", 0))
        self.changed = False
