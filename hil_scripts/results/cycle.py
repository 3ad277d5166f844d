"""A drive cycle's figures (summary.json ``cycle``, docs/summary.md) from the two nodes' per-step
logs, or from the same columns read off a trace (`tcu-hil review --cycle`): how well the vehicle
followed the trace, the time in each gear, the gear changes by shift type, hunting, and the
downshifts the schedule asked for that the TCU held."""
from __future__ import annotations

from collections import Counter

import numpy as np

from dbc.messages import SAMPLE_S
from tcu.phases import ShiftPhase, ShiftType

from hil_scripts.results.format import fmt

_IDLE = int(ShiftPhase.IDLE)


def _type_name(v: float) -> str:
    try:
        return ShiftType(int(v)).name.lower()
    except ValueError:
        return str(int(v))


def cycle_figures(cycle, tcu: dict, plant: dict, hunting_window_s: float, hunting_band_pct: float) -> dict:
    """``tcu`` and ``plant``: the nodes' logs (columns by name, as in nodes/*.npz). Hunting
    as the schedule's guard means it: a gear change undone within the window, on a steady
    pedal (at the second shift's start within the band of where it was at the first's)."""
    t = plant["step"].astype(float) * SAMPLE_S  # the plant's state at step k is at k ms
    on = t <= cycle.duration_s + 1e-9
    v = plant["vehicle_speed_m_s"][on] * 3.6
    err = np.interp(t[on], cycle.time_s, cycle.speed_kmh) - v
    i = int(np.argmax(np.abs(err))) if len(err) else 0
    gear, phase, ts = tcu["gear"], tcu["phase"], tcu["t_s"]
    shift_type = tcu.get("shift_type", np.zeros_like(gear))
    requested = tcu.get("requested_gear", gear)
    # gear changes: a shift's end in another gear than it started in, typed as it ran
    changes = []  # (time s, from gear, to gear, type, pedal at the start)
    pedal = plant.get("pedal_pct")
    active = phase != _IDLE
    starts = np.flatnonzero(active & ~np.r_[False, active[:-1]])
    for s0 in starts:
        e = s0 + int(np.argmax(~active[s0:])) if (~active[s0:]).any() else len(gear)
        if e < len(gear) and gear[e] != gear[max(s0 - 1, 0)]:
            p0 = float(np.interp(ts[s0], t, pedal)) if pedal is not None else 0.0
            # typed as the shift ran: its first type reported (a trace's status frame, 10 ms,
            # may still say none at the shift's first step)
            ran = shift_type[s0:e]
            typed = ran[ran != 0]
            changes.append((float(ts[e]), int(gear[max(s0 - 1, 0)]), int(gear[e]),
                            _type_name(typed[0] if len(typed) else 0), p0))
    hunting = sum(1 for a, b in zip(changes, changes[1:])
                  if b[2] == a[1] and b[0] - a[0] < hunting_window_s and abs(b[4] - a[4]) < hunting_band_pct)
    # between shifts, the schedule asking for a gear below the one engaged: a downshift held
    held = (~active) & (requested > 0) & (requested < gear)
    held_onsets = int(np.sum(held & ~np.r_[False, held[:-1]]))
    dt = float(np.median(np.diff(ts))) if len(ts) > 1 else SAMPLE_S
    return {
        "name": cycle.name, "duration_s": cycle.duration_s, "distance_km": round(cycle.distance_m / 1e3, 3),
        "driven_km": round(float(np.sum(plant["vehicle_speed_m_s"][on]) * SAMPLE_S / 1e3), 3),
        "speed_error_kmh": {"rms": round(float(np.sqrt(np.mean(err ** 2))), 3) if len(err) else None,
                            "max": round(float(abs(err[i])), 3) if len(err) else None,
                            "max_at_s": round(float(t[on][i]), 3) if len(err) else None},
        "time_in_gear_s": {str(g): round(float(np.sum(gear == g)) * dt, 3) for g in sorted(set(gear.astype(int)))},
        "gear_changes": len(changes),
        "gear_changes_by_type": dict(Counter(c[3] for c in changes)),
        "hunting_events": hunting,
        "downshifts_held": held_onsets,
    }


def by_type(shifts: list[dict]) -> dict:
    """Per shift type: how many, how many completed or called off, and the worst of each figure."""
    out: dict[str, dict] = {}
    for sh in shifts:
        row = out.setdefault(sh.get("type") or "unknown", {"n": 0, "completed": 0, "called_off": 0})
        row["n"] += 1
        row["completed"] += int(sh["shift_completed"])
        row["called_off"] += int(bool(sh.get("shift_called_off")))
        for key, worst in (("max_abs_slip_error_rad_s", max), ("inertia_phase_s", max),
                           ("lockup_jerk_max_m_s3", max), ("clutch_b_energy_kj", max),
                           ("max_turbine_flare_rad_s", max), ("min_output_torque_nm", min)):
            v = sh.get(key)
            if v is not None:
                row[key] = v if key not in row else worst(row[key], v)
    return out


def all_shifts_completed(shifts: list[dict]) -> bool:
    """Every shift started reached its gear, or the driver called it off (an answer, not a failure)."""
    return all(sh["shift_completed"] or sh.get("shift_called_off") for sh in shifts)


def cycle_exit_code(cy: dict | None) -> int:
    """A cycle run's exit code, from its figures: 0 when it ran to the cycle's end and every
    shift it started completed (or was called off), 1 otherwise (run and review alike)."""
    return 0 if cy and cy["completed"] and cy["all_shifts_completed"] else 1


def cycle_line(cy: dict) -> str:
    """The cycle's one line in the printout of a run or a review."""
    se = cy["speed_error_kmh"]
    return (f"cycle {cy['name']:<15} {cy['duration_s']:g} s, {cy['driven_km']} km; speed error RMS "
            f"{fmt(se['rms'], 2)} max {fmt(se['max'], 2)} km/h; gear changes {cy['gear_changes_by_type'] or 0}; "
            f"hunting {cy['hunting_events']}; downshifts held {cy['downshifts_held']}")
