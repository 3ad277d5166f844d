"""Figures (matplotlib, Agg backend): a shift in the spirit of the paper's Figs. 4-6, the
controller comparison, and a replay against its recording."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tcu.phases import ShiftPhase  # noqa: E402

from hil_scripts.results.record import RunRecord  # noqa: E402

RAD_S_TO_RPM = 60.0 / (2.0 * np.pi)


def _window(rec: RunRecord, shift: dict | None):
    t = rec["t_s"]
    if not shift:
        return np.ones_like(t, dtype=bool)
    t0 = shift["shift_start_s"] - 0.2
    t1 = (shift.get("lockup_s") or shift["shift_end_s"]) + 0.4
    return (t >= t0) & (t <= t1)


def _shade_phases(ax, t, phase):
    colors = {ShiftPhase.FILL: "#f2e6ff", ShiftPhase.TORQUE: "#fff2cc", ShiftPhase.INERTIA: "#e2f0d9",
              ShiftPhase.LOCKUP: "#deebf7"}
    for p, c in colors.items():
        m = phase == p
        if m.any():
            ax.fill_between(t, 0, 1, where=m, color=c, transform=ax.get_xaxis_transform(), lw=0)


def plot_shift(rec: RunRecord, shift: dict | None, path: Path, title: str) -> Path:
    w = _window(rec, shift)
    t = rec["t_s"][w]
    c = {k: rec[k][w] for k in rec.cols}
    fig, axs = plt.subplots(3, 2, figsize=(13, 10), sharex=True)
    fig.suptitle(title)
    ax = axs[0, 0]
    ax.plot(t, c["slip_rad_s"], label="clutch-B slip")
    ref = np.where(c["phase"] == ShiftPhase.INERTIA, c["slip_ref_rad_s"], np.nan)
    ax.plot(t, ref, "--", label="reference")
    ax.set_ylabel("slip [rad/s]")
    ax = axs[0, 1]
    err = np.where(c["phase"] == ShiftPhase.INERTIA, c["slip_rad_s"] - c["slip_ref_rad_s"], np.nan)
    ax.plot(t, err, color="C3", label="slip - reference")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_ylabel("tracking error [rad/s]")
    ax = axs[1, 0]
    ax.plot(t, c["pressure_b_kpa"], label="p_B true")
    ax.plot(t, c["pressure_b_est_kpa"], "--", label="p_B estimated")
    pdes = np.where(c["phase"] == ShiftPhase.INERTIA, c["pressure_b_des_kpa"], np.nan)
    ax.plot(t, pdes, ":", label="p_B desired (x2d)")
    ax.plot(t, c["pressure_a_kpa"], label="p_A true", alpha=0.7)
    ax.set_ylabel("pressure [kPa]")
    ax = axs[1, 1]
    ax.plot(t, c["valve_a_current_a"], label="valve A")
    ax.plot(t, c["valve_b_current_a"], label="valve B")
    ax.set_ylabel("valve current [A]")
    ax = axs[2, 0]
    ax.plot(t, c["engine_speed_rad_s"] * RAD_S_TO_RPM, label="engine")
    ax.plot(t, c["turbine_speed_rad_s"] * RAD_S_TO_RPM, label="turbine")
    ax.plot(t, c["output_speed_rad_s"] * RAD_S_TO_RPM, label="output")
    ax.set_ylabel("speed [rpm]")
    ax = axs[2, 1]
    ax.plot(t, c["output_torque_nm"], label="output torque")
    ax.set_ylabel("output torque [N·m]")
    ax2 = ax.twinx()
    ax2.plot(t, c["vehicle_accel_m_s2"], color="C2", alpha=0.8, label="vehicle accel")
    ax2.set_ylabel("vehicle accel [m/s²]", color="C2")
    for a in axs.flat:
        _shade_phases(a, t, c["phase"])
        a.grid(alpha=0.3)
        a.legend(loc="best", fontsize=8)
    for a in axs[-1]:
        a.set_xlabel("time [s]  (shading: fill / torque / inertia / lock-up)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_tracking_comparison(runs: dict[str, tuple[RunRecord, dict]], path: Path, title: str) -> Path:
    """Tracking error of several controllers over the inertia phase (the paper's Fig. 4 view)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, (rec, summ) in runs.items():
        m = rec["phase"] == ShiftPhase.INERTIA
        if not m.any():
            continue
        t = rec["t_s"][m] - rec["t_s"][m][0]
        e = rec["slip_rad_s"][m] - rec["slip_ref_rad_s"][m]
        ax.plot(t, e, label=f"{label} (max {np.max(np.abs(e)):.1f} rad/s)")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time since inertia-phase start [s]")
    ax.set_ylabel("slip tracking error [rad/s]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_replay(res, path: Path, title: str) -> Path:
    t = res.t_s
    r, p = res.recorded.values, res.replayed.values
    fig, axs = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    fig.suptitle(title)
    for ax, s in zip(axs[:2], ("ValveB_Current", "ValveA_Current")):
        ax.plot(t, r[s], label=f"{s} recorded", lw=1.6)
        ax.plot(t, p[s], "--", label=f"{s} replayed", lw=1.2)
        ax.set_ylabel("current [A]")
    ax = axs[2]
    for s in ("ValveB_Current", "ValveA_Current"):
        ax.plot(t, (p[s] - r[s]) * 1e3, label=f"{s} replayed - recorded")
    ax.set_ylabel("difference [mA]")
    ax = axs[3]
    ax.plot(t, p["PressureB_Des"] - r["PressureB_Des"], label="PressureB_Des replayed - recorded")
    ax.plot(t, p["PressureB_Est"] - r["PressureB_Est"], label="PressureB_Est replayed - recorded")
    ax.set_ylabel("difference [kPa]")
    ax.set_xlabel("time [s]")
    for a in axs:
        a.grid(alpha=0.3)
        a.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


TYPE_COLORS = {"power_on_up": "C0", "power_off_up": "C2", "coast_down": "C1", "power_on_down": "C3"}


def plot_cycle(cycle, plant: dict, shifts: list[dict], path: Path, title: str) -> Path:
    """A drive cycle's overview: the vehicle's speed against the trace, the pedal and the brake
    the driver model gave, and the gear, each shift marked by its type. ``plant``: the plant's
    per-step log (nodes/plant.npz columns)."""
    t = plant["step"].astype(float) * 1e-3
    fig, axs = plt.subplots(3, 1, figsize=(13, 9), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    fig.suptitle(title)
    ax = axs[0]
    ax.plot(cycle.time_s, cycle.speed_kmh, color="k", lw=1.0, label=f"trace ({cycle.name})")
    ax.plot(t, plant["vehicle_speed_m_s"] * 3.6, color="C4", lw=1.2, label="vehicle")
    ax.set_ylabel("speed [km/h]")
    ax = axs[1]
    ax.plot(t, plant["pedal_pct"], color="C2", label="accelerator pedal [%]")
    ax.plot(t, plant["brake_pressure_bar"], color="C3", label="brake pressure [bar]")
    ax.set_ylabel("pedal [%], brake [bar]")
    ax = axs[2]
    gear = np.full(len(t), np.nan)
    if len(shifts):
        gear[:] = shifts[0]["from_gear"]
        for sh in shifts:
            gear[t >= sh["shift_end_s"]] = sh["to_gear"]
    ax.step(t, gear, where="post", color="k", label="gear")
    ax.set_ylabel("gear")
    ax.set_yticks([1, 2])
    seen = set()
    for sh in shifts:
        kind = sh.get("type") or "unknown"
        for a in axs:
            a.axvline(sh["shift_start_s"], color=TYPE_COLORS.get(kind, "C7"), lw=0.8, alpha=0.7,
                      label=kind if (a is axs[0] and kind not in seen) else None)
        seen.add(kind)
    for a in axs:
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("time [s]  (lines: shifts, by type)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
