"""Shift-quality figures from a RunRecord (offline sim, HIL run or reviewed trace alike).

Definitions (also written into every summary under "definitions"):
- inertia phase: samples whose ShiftPhase is `inertia`; its duration runs from the first
  such sample to the first sample after it in another phase (lock-up detected);
- slip tracking error: ClutchBSlip - SlipRef over the inertia phase (max |.| and RMS);
- observer error: PressureB_Est - PressureB (ground truth) over the inertia phase;
- lock-up jerk: derivative of vehicle acceleration after a 10 ms centred moving average
  (removes 1 ms quantisation noise, keeps the drive-shaft mode), max |.| from 20 ms before
  to 300 ms after lock-up;
- clutch-B friction energy: integral of slip x clutch-B torque over the shift.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tcu.phases import ShiftPhase, ShiftType

from hil_scripts.results.record import RunRecord

DEFINITIONS = {
    "inertia_phase_s": "first inertia-phase sample to the first sample after it in another phase",
    "max_abs_slip_error_rad_s": "max |ClutchBSlip - SlipRef| over the inertia phase",
    "rms_slip_error_rad_s": "RMS of ClutchBSlip - SlipRef over the inertia phase",
    "max_abs_pressure_est_error_kpa": "max |PressureB_Est - PressureB| over the inertia phase",
    "lockup_jerk_max_m_s3": "max |d/dt accel| (accel smoothed 10 ms centred) from lock-up -20 ms to +300 ms",
    "clutch_b_energy_kj": "integral of clutch-B slip x torque over the shift",
}
JERK_SMOOTH_S = 0.010
JERK_WINDOW_S = (-0.020, 0.300)
_SHIFT_PHASES = (ShiftPhase.FILL, ShiftPhase.TORQUE, ShiftPhase.INERTIA, ShiftPhase.LOCKUP,
                 ShiftPhase.ABORT_RAMP, ShiftPhase.ABORT_RETURN)


@dataclass(frozen=True)
class ShiftSegment:
    start: int  # first sample of the shift (fill start)
    end: int  # first sample after it (back in a steady phase), or len(record)


def find_shifts(rec: RunRecord) -> list[ShiftSegment]:
    phase = rec["phase"]
    active = np.isin(phase, [int(p) for p in _SHIFT_PHASES])
    edges = np.flatnonzero(np.diff(active.astype(np.int8)))
    starts = list(edges[~active[edges]] + 1)
    ends = list(edges[active[edges]] + 1)
    if len(active) and active[0]:
        starts.insert(0, 0)
    if len(ends) < len(starts):
        ends.append(len(phase))
    return [ShiftSegment(int(s), int(e)) for s, e in zip(starts, ends)]


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or len(x) < n:
        return x
    k = np.ones(n) / n
    return np.convolve(np.pad(x, (n // 2, n - 1 - n // 2), mode="edge"), k, mode="valid")


def _shift_type(rec: RunRecord, sl: slice) -> str | None:
    """The shift's type as TCU_Status said it (the most frequent non-zero value over the shift:
    the status frame comes every 10 ms); None where the record has no type."""
    if "shift_type" not in rec:
        return None
    v = rec["shift_type"][sl]
    v = v[np.isfinite(v) & (v > 0)].astype(int)
    if not len(v):
        return None
    k = int(np.bincount(v).argmax())
    try:
        return ShiftType(k).name.lower()
    except ValueError:
        return str(k)


def shift_metrics(rec: RunRecord, seg: ShiftSegment) -> dict:
    t = rec["t_s"]
    phase = rec["phase"][seg.start:seg.end]
    sl = slice(seg.start, seg.end)
    out = {
        "shift_start_s": float(t[seg.start]),
        "shift_end_s": float(t[seg.end - 1]),
        # idle again in another gear than before it (a 2->1 too; an abort back is not complete)
        "shift_completed": bool(seg.end < len(t) and rec["phase"][seg.end] == ShiftPhase.IDLE
                                and rec["gear"][seg.end] != (rec["gear"][seg.start - 1] if seg.start > 0 else 1)),
        "shift_aborted": bool(np.isin(phase, [ShiftPhase.ABORT_RAMP, ShiftPhase.ABORT_RETURN]).any()),
        "from_gear": int(rec["gear"][seg.start - 1]) if seg.start > 0 else 1,
        "to_gear": int(rec["gear"][min(seg.end, len(t) - 1)]),
        "type": _shift_type(rec, sl),
    }
    # the driver's change of mind: idle again in the gear it started in, without an abort
    out["shift_called_off"] = bool(seg.end < len(t) and rec["phase"][seg.end] == ShiftPhase.IDLE
                                   and not out["shift_aborted"] and out["to_gear"] == out["from_gear"])
    inertia = np.flatnonzero(phase == ShiftPhase.INERTIA)
    keys = ("inertia_phase_s", "max_abs_slip_error_rad_s", "rms_slip_error_rad_s",
            "max_abs_pressure_est_error_kpa", "lockup_jerk_max_m_s3", "inertia_start_s", "lockup_s",
            "slip_at_inertia_start_rad_s", "slip_at_lockup_rad_s")
    out.update({k: None for k in keys})
    if len(inertia):
        i0 = seg.start + int(inertia[0])
        i1 = i0 + int(np.argmax(rec["phase"][i0:] != ShiftPhase.INERTIA)) if (rec["phase"][i0:] != ShiftPhase.INERTIA).any() else len(t)
        ii = slice(i0, i1)
        err = rec["slip_rad_s"][ii] - rec["slip_ref_rad_s"][ii]
        out["inertia_start_s"] = float(t[i0])
        out["slip_at_inertia_start_rad_s"] = float(rec["slip_rad_s"][i0])
        if i1 < len(t):
            out["lockup_s"] = float(t[i1])
            # > lock-up threshold when the inertia phase ended on its time limit
            out["slip_at_lockup_rad_s"] = float(rec["slip_rad_s"][i1])
            out["inertia_phase_s"] = float(t[i1] - t[i0])
        out["max_abs_slip_error_rad_s"] = float(np.max(np.abs(err)))
        out["rms_slip_error_rad_s"] = float(np.sqrt(np.mean(err * err)))
        pe = rec["pressure_b_est_kpa"][ii] - rec["pressure_b_kpa"][ii]
        if np.isfinite(pe).any():
            out["max_abs_pressure_est_error_kpa"] = float(np.nanmax(np.abs(pe)))
        if i1 < len(t):
            dt = float(np.median(np.diff(t)))
            acc = _moving_average(rec["vehicle_accel_m_s2"], max(1, int(round(JERK_SMOOTH_S / dt))))
            jerk = np.gradient(acc, t)
            w = (t >= t[i1] + JERK_WINDOW_S[0]) & (t <= t[i1] + JERK_WINDOW_S[1])
            if w.any() and np.isfinite(jerk[w]).any():
                out["lockup_jerk_max_m_s3"] = float(np.nanmax(np.abs(jerk[w])))
    power = rec["clutch_b_power_w"][sl]
    if np.isfinite(power).any():
        out["clutch_b_energy_kj"] = float(np.trapezoid(np.nan_to_num(power), t[sl]) / 1000.0)
    else:
        out["clutch_b_energy_kj"] = None
    out["max_turbine_flare_rad_s"] = float(np.max(rec["turbine_speed_rad_s"][sl] - rec["turbine_speed_rad_s"][seg.start]))
    out["min_output_torque_nm"] = float(np.nanmin(rec["output_torque_nm"][sl]))
    return out


def summarize(rec: RunRecord, *, phases: bool = False) -> dict:
    """Run summary: the first shift's figures at the top level, every shift under "shifts";
    with ``phases`` each shift also gets its index (from 1) and its phase table (run, review)."""
    shifts = [shift_metrics(rec, s) for s in find_shifts(rec)]
    first = shifts[0] if shifts else {
        "shift_completed": False, "inertia_phase_s": None, "max_abs_slip_error_rad_s": None,
        "rms_slip_error_rad_s": None, "max_abs_pressure_est_error_kpa": None,
        "lockup_jerk_max_m_s3": None, "clutch_b_energy_kj": None}
    summary = {k: rec.meta.get(k) for k in ("scenario", "controller", "mode")}
    summary.update(first)
    summary["n_shifts"] = len(shifts)
    summary["duration_s"] = float(rec["t_s"][-1] - rec["t_s"][0]) if len(rec) else 0.0
    summary["shifts"] = shifts
    if phases:
        for i, sh in enumerate(shifts):
            sh["index"] = i + 1
            sh["phases"] = phase_table(rec, sh)
    summary["definitions"] = DEFINITIONS
    return summary


def phase_table(rec, shift: dict) -> list[dict]:
    """Phases of one shift: name, start, end (first sample after), duration."""
    t, ph = rec["t_s"], rec["phase"]
    i0 = int(np.searchsorted(t, shift["shift_start_s"]))
    i1 = int(np.searchsorted(t, shift["shift_end_s"], side="right"))
    rows = []
    j = i0
    while j < i1:
        k = j
        while k < i1 and ph[k] == ph[j]:
            k += 1
        end_t = float(t[k]) if k < len(t) else float(t[k - 1])
        try:
            name = ShiftPhase(int(ph[j])).name.lower()
        except ValueError:
            name = str(ph[j])
        rows.append({"phase": name, "start_s": float(t[j]), "end_s": end_t, "duration_s": end_t - float(t[j])})
        j = k
    return rows
