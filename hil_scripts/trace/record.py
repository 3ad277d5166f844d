"""A decoded trace as a RunRecord (1 ms rows), the input of the metrics and plots.

Signals are held from their last frame (10 ms frames at 10 ms resolution). ``ShiftPhase`` is
only on the 10 ms ``TCU_Status``; the transitions that the run-summary figures depend on are
placed at the 1 ms sample by what the 1 ms frames show (see ``refine_phases``). Clutch-B
torque is not on the bus: ``clutch_b_power_w`` is derived from ``PressureB`` (truth; else the
TCU's estimate), the slip and the controller's nominal clutch-B parameters and mu table
(calibration), see ``clutch_b_power``.
"""
from __future__ import annotations


import numpy as np

from dbc.messages import SAMPLE_S
from tcu.phases import ControllerKind, ShiftPhase

from hil_scripts.results.record import COLUMNS, RunRecord

from hil_scripts.trace.decode import Decoded


def _held(dec: Decoded, message: str, signal: str) -> np.ndarray:
    """Signal value at every row, held from the message's last valid frame at or before it."""
    log = dec.messages.get(message)
    out = np.full(dec.n_rows, np.nan)
    if log is None or signal not in log.signals or not log.rows_valid:
        return out
    r = np.asarray(log.rows_valid)
    v = np.asarray(log.signals[signal], dtype=float)
    if len(r) > 1 and (np.diff(r) < 0).any():
        o = np.argsort(r, kind="stable")
        r, v = r[o], v[o]
    idx = np.searchsorted(r, np.arange(dec.n_rows), side="right") - 1
    ok = idx >= 0
    out[ok] = v[idx[ok]]
    return out


def _interpolated(dec: Decoded, message: str, signal: str) -> np.ndarray:
    """A smooth signal of a decimated message (a profile's 10 ms review frames) at every row:
    linear between its frames, held before the first and after the last."""
    log = dec.messages.get(message)
    out = np.full(dec.n_rows, np.nan)
    if log is None or signal not in log.signals or not log.rows_valid:
        return out
    r = np.asarray(log.rows_valid, dtype=float)
    v = np.asarray(log.signals[signal], dtype=float)
    o = np.argsort(r, kind="stable")
    return np.interp(np.arange(dec.n_rows, dtype=float), r[o], v[o])


def _at_rows(dec: Decoded, message: str, signal: str) -> np.ndarray:
    """Signal value at rows with a frame of `message` (last one of the row), NaN elsewhere."""
    log = dec.messages.get(message)
    out = np.full(dec.n_rows, np.nan)
    if log is None or signal not in log.signals:
        return out
    out[np.asarray(log.rows_valid, dtype=int)] = np.asarray(log.signals[signal], dtype=float)
    return out


# --- derived quantities --------------------------------------------------------------------
def clutch_b_power(slip_rad_s: np.ndarray, pressure_kpa: np.ndarray, cal) -> np.ndarray:
    """Friction power of clutch B [W] = slip x T_B with the controller's nominal clutch model:
    T_B = mu(|slip|) R N max(A p - F_s, 0) sign(slip), mu from the calibration's table.
    The plant's own clutch differs (mu and spring scale of the scenario): this is the nominal
    estimate, not the plant's internal figure."""
    cb = cal.clutch_b
    mu = np.interp(np.abs(slip_rad_s), np.asarray(cb.mu_slip_rad_s, float), np.asarray(cb.mu, float))
    force = np.maximum(cb.piston_area_m2 * pressure_kpa * 1000.0 - cb.spring_force_n, 0.0)
    torque = mu * cb.radius_m * cb.surfaces * force * np.sign(slip_rad_s)
    return slip_rad_s * torque


def refine_phases(dec: Decoded, phase_hold: np.ndarray, valve_a: np.ndarray, valve_b: np.ndarray,
                  inertia_marker: np.ndarray, valve_max_a: float) -> tuple[np.ndarray, list[str]]:
    """1 ms ShiftPhase from the 10 ms TCU_Status, with the transitions placed at the sample:

    * into / out of INERTIA: TCU_Debug carries SlipRef, SlipError, PressureB_Des and
      IntegralState only in the inertia phase (0 elsewhere): the first / last sample with any
      of them non-zero;
    * IDLE (1st) -> FILL: the first sample after the last IDLE status with valve B current > 0;
    * LOCKUP -> IDLE: the sample after the first one (after the last LOCKUP status) with valve B
      at its maximum (+-1 ms: the trace cannot tell the two apart);
    * any other transition (e.g. FILL -> TORQUE): at the status frame that first reports it
      (up to 10 ms late).
    Returns (phase per row, notes)."""
    phase = phase_hold.copy()
    notes: list[str] = []
    n = len(phase)
    status_rows = np.asarray(dec.messages["TCU_Status"].rows_valid, dtype=int) if "TCU_Status" in dec.messages else np.array([], int)
    status_phase = phase_hold[status_rows] if len(status_rows) else np.array([])
    # transitions between consecutive status frames
    for a, b, pa, pb in zip(status_rows[:-1], status_rows[1:], status_phase[:-1], status_phase[1:]):
        if pa == pb:
            continue
        win = np.arange(a + 1, b + 1)
        j = None
        if pa == ShiftPhase.IDLE and pb == ShiftPhase.FILL:
            hit = np.flatnonzero(valve_b[win] > 0)
            j = int(win[hit[0]]) if len(hit) else None
        elif pa == ShiftPhase.LOCKUP and pb == ShiftPhase.IDLE:
            # The lock-up ramp ends with valve B at its maximum; the logic enters IDLE when the
            # ramp time has elapsed, which at the DBC's resolution is the sample after the first
            # one at the maximum, or that sample itself (float compare in the logic): +-1 ms.
            hit = np.flatnonzero(valve_b[win] >= valve_max_a - 0.5e-4)
            j = min(int(win[hit[0]]) + 1, int(b)) if len(hit) else None
        if j is not None:
            phase[a + 1:j] = pa
            phase[j:b + 1] = pb
    # inertia from the debug markers (exact at 1 ms), overriding the hold around it
    m = inertia_marker & np.isin(phase, [ShiftPhase.TORQUE, ShiftPhase.INERTIA, ShiftPhase.LOCKUP,
                                         ShiftPhase.ABORT_RAMP])
    if len(status_rows):
        edges = np.flatnonzero(np.diff(np.r_[0, m.astype(np.int8), 0]))
        for s, e in zip(edges[::2], edges[1::2]):
            # previously held-INERTIA rows around the marker block take the neighbouring phase
            lo = s
            while lo > 0 and phase[lo - 1] == ShiftPhase.INERTIA:
                lo -= 1
            hi = e
            while hi < n and phase[hi] == ShiftPhase.INERTIA:
                hi += 1
            before = phase[lo - 1] if lo > 0 else ShiftPhase.TORQUE
            after = _next_status_phase(status_rows, status_phase, e - 1, ShiftPhase.LOCKUP)
            phase[lo:s] = before
            phase[s:e] = ShiftPhase.INERTIA
            phase[e:hi] = after
        if not m.any() and (phase == ShiftPhase.INERTIA).any():
            notes.append("inertia phase from TCU_Status only (no TCU_Debug markers): boundaries to 10 ms")
    notes.append("phase transitions other than idle->fill, into/out of inertia and lock-up->idle are "
                 "placed at the TCU_Status frame that first reports them (10 ms resolution)")
    return phase, notes


def _next_status_phase(rows, phases, after_row, default):
    k = np.searchsorted(rows, after_row, side="right")
    for p in phases[k:]:
        if p != ShiftPhase.INERTIA:
            return p
    return default


def build_record(dec: Decoded, cal, meta: dict | None = None) -> RunRecord:
    """The trace as a RunRecord (columns of record.COLUMNS, one row per plant step)."""
    H = lambda m, s: _held(dec, m, s)  # noqa: E731
    c: dict[str, np.ndarray] = {"t_s": dec.row_t_s}
    c["throttle_pct"] = H("PLANT_Powertrain", "ThrottlePos")
    c["engine_torque_nm"] = H("PLANT_Powertrain", "EngineTorque")
    c["engine_speed_rad_s"] = H("PLANT_Speeds", "EngineSpeed")
    c["turbine_speed_rad_s"] = H("PLANT_Speeds", "TurbineSpeed")
    c["slip_rad_s"] = H("PLANT_Speeds", "ClutchBSlip")
    # x2 = w_t - w_out: the output speed at 1 ms from the speeds frame; 10 ms frame otherwise
    out_speed = c["turbine_speed_rad_s"] - c["slip_rad_s"]
    pt_out = H("PLANT_Powertrain", "OutputSpeed")
    c["output_speed_rad_s"] = np.where(np.isfinite(out_speed), out_speed, pt_out)
    c["pressure_a_kpa"] = H("PLANT_Truth", "PressureA")
    c["pressure_b_kpa"] = H("PLANT_Truth", "PressureB")
    c["output_torque_nm"] = H("PLANT_Truth", "OutputTorque")
    c["vehicle_accel_m_s2"] = H("PLANT_Truth", "VehicleAccel")
    c["vehicle_speed_m_s"] = H("PLANT_Time" if "PLANT_Time" in dec.messages else "PLANT_Truth", "VehicleSpeed")
    c["valve_a_current_a"] = H("TCU_ValveCmd", "ValveA_Current")
    c["valve_b_current_a"] = H("TCU_ValveCmd", "ValveB_Current")
    c["slip_ref_rad_s"] = H("TCU_Debug", "SlipRef")
    debug = dec.messages.get("TCU_Debug")
    if debug is not None and len(debug.rows_valid) * 3 < dec.n_rows:
        # TCU_Debug decimated (a profile's 10 ms review frames): the reference is a smooth
        # trajectory, zero outside the inertia phase; interpolate inside it, not hold
        ref = _interpolated(dec, "TCU_Debug", "SlipRef")
        held = c["slip_ref_rad_s"]
        c["slip_ref_rad_s"] = np.where((held != 0) & (ref != 0), ref, held)
    c["slip_error_rad_s"] = H("TCU_Debug", "SlipError")
    c["pressure_b_est_kpa"] = H("TCU_Debug", "PressureB_Est")
    c["pressure_b_des_kpa"] = H("TCU_Debug", "PressureB_Des")
    c["integral_state"] = H("TCU_Debug", "IntegralState")
    phase_hold = H("TCU_Status", "ShiftPhase")
    c["gear"] = H("TCU_Status", "CurrentGear")
    c["target_gear"] = H("TCU_Status", "TargetGear")
    notes: list[str] = []
    if np.isfinite(phase_hold).any():
        # rows before the first status frame: the first status's phase
        first = np.flatnonzero(np.isfinite(phase_hold))[0]
        for k in ("gear", "target_gear"):
            c[k][:first] = c[k][first]
        phase_hold[:first] = phase_hold[first]
        marker = np.zeros(dec.n_rows, dtype=bool)
        for s in ("SlipRef", "SlipError", "PressureB_Des", "IntegralState"):
            v = _at_rows(dec, "TCU_Debug", s)
            marker |= np.isfinite(v) & (v != 0)
        # rows without a debug frame of their own keep the neighbour's marker (held)
        dbg = _at_rows(dec, "TCU_Debug", "SlipRef")
        if np.isnan(dbg).any() and np.isfinite(dbg).any():
            held = _held(dec, "TCU_Debug", "SlipRef")
            hm = np.zeros(dec.n_rows, dtype=bool)
            for s in ("SlipRef", "SlipError", "PressureB_Des", "IntegralState"):
                v = _held(dec, "TCU_Debug", s)
                hm |= np.isfinite(v) & (v != 0)
            marker = np.where(np.isfinite(dbg), marker, hm & np.isfinite(held))
        phase, notes = refine_phases(dec, phase_hold, np.nan_to_num(c["valve_a_current_a"]),
                                     np.nan_to_num(c["valve_b_current_a"]), marker, cal.valve.current_max_a)
        # gear 1 -> 2 happens at the lock-up entry (end of the inertia phase) when it falls in
        # the status period that first reports gear 2
        g = c["gear"]
        for j in np.flatnonzero((np.diff(phase) != 0) & (phase[1:] == ShiftPhase.LOCKUP)) + 1:
            k = j
            while k < len(g) and g[k] == 1 and k - j < 10:
                k += 1
            if k < len(g) and g[k] == 2 and k - j < 10:
                g[j:k] = 2
    else:
        phase = phase_hold
        notes.append("no TCU_Status frames: no shift phases")
    c["phase"] = phase
    p_src = c["pressure_b_kpa"]
    p_from = "PLANT_Truth.PressureB"
    if not np.isfinite(p_src).any():
        p_src, p_from = c["pressure_b_est_kpa"], "TCU_Debug.PressureB_Est (no PLANT_Truth in the trace)"
    c["clutch_b_power_w"] = clutch_b_power(c["slip_rad_s"], p_src, cal)
    rec_meta = {"mode": "review", "timebase": dec.timebase, "phase_notes": notes,
                "clutch_b_energy_from": (f"slip (PLANT_Speeds.ClutchBSlip) x nominal clutch-B torque from {p_from}: "
                                         f"mu(|slip|) table, R, N, piston area and return spring of calibration "
                                         f"{cal.source}; the plant's clutch differs (scenario mismatch), so this is an "
                                         f"estimate, not the plant's internal figure")}
    rec_meta.update(meta or {})
    cols = {k: np.asarray(c[k], dtype=float) for k in COLUMNS}
    shift_type = H("TCU_Status", "ShiftType")  # (0 on a bus without DRIVER_Demand)
    if np.isfinite(shift_type).any():
        cols["shift_type"] = shift_type
    return RunRecord(cols, rec_meta)


def controller_of(dec: Decoded) -> str | None:
    log = dec.messages.get("TCU_Status")
    if not log or not log.signals.get("Controller"):
        return None
    try:
        return ControllerKind(int(log.signals["Controller"][0])).label
    except ValueError:
        return None


def cycle_logs(dec: Decoded, rec: RunRecord) -> tuple[dict, dict]:
    """The TCU's and the plant's per-step columns that the cycle figures use
    (hil_scripts.results.cycle.cycle_figures), as a trace has them: one row per plant step with
    a vehicle speed (PLANT_Time, 1 ms), the driver's pedal and brake (DRIVER_Demand, 10 ms) and
    the TCU's shift type and requested gear (TCU_Status, 10 ms) held between their frames."""
    ok = np.isfinite(rec["vehicle_speed_m_s"])
    t = rec["t_s"][ok]
    held = lambda m, s: np.nan_to_num(_held(dec, m, s)[ok])  # noqa: E731  (0 before its first frame)
    plant = {"step": np.round(t / SAMPLE_S), "vehicle_speed_m_s": rec["vehicle_speed_m_s"][ok],
             "pedal_pct": held("DRIVER_Demand", "AccelPedal"),
             "brake_pressure_bar": held("DRIVER_Demand", "BrakePressure")}
    tcu = {"t_s": t, "gear": rec["gear"][ok], "phase": rec["phase"][ok],
           "shift_type": held("TCU_Status", "ShiftType"), "requested_gear": held("TCU_Status", "RequestedGear")}
    return tcu, plant
