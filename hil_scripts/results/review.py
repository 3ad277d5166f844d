"""`tcu-hil review`'s work: one trace in, the run summary out (summary.json in the schema of
`tcu-hil run`, docs/summary.md; mode "review"), with report.md and a figure per shift."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dbc.profiles import get_profile
from dbc.secoc import load_key
from tcu.calibration import load_calibration

from hil_scripts.results.cycle import all_shifts_completed, by_type, cycle_figures
from hil_scripts.results.metrics import DEFINITIONS, summarize
from hil_scripts.results.plots import plot_shift
from hil_scripts.results.report import report_markdown
from hil_scripts.trace.decode import decode_trace, detect_profile
from hil_scripts.trace.faults_seen import faults_seen
from hil_scripts.trace.isotp import diagnostic_exchanges
from hil_scripts.trace.reader import read_trace
from hil_scripts.trace.record import build_record, controller_of, cycle_logs
from hil_scripts.xcp.review import review_trace
from hil_scripts.trace.stats import bus_load_stats, e2e_stats, fault_stats, message_stats

REVIEW_DEFINITIONS = {
    **DEFINITIONS,
    "clutch_b_energy_kj": "integral of clutch-B slip x torque over the shift; the torque is not on the bus: "
                          "nominal clutch-B model (calibration mu table, R, N, A, F_s) at PLANT_Truth.PressureB",
    "period statistics": "from frame timestamps (virtual time in lockstep traces); a gap is an interval longer "
                         "than 3 nominal periods (GenMsgCycleTime)",
    "e2e": "receiver-side AUTOSAR E2E profile 2 checks replayed over the trace (dbc/e2e.py): CRC errors, counter "
           "jumps, timeouts (no valid frame for 3 cycle times)",
    "bus load": "bits per whole second of trace, each frame at its worst-case stuffed length incl. inter-frame space",
}



def _load_db(path: Path | None):
    if path is None:
        return None
    import cantools
    if not path.exists():
        raise ValueError(f"--dbc {path}: no such file")
    try:
        return cantools.database.load_file(str(path), strict=False)
    except Exception as exc:
        raise ValueError(f"--dbc {path}: not a DBC file cantools can load: {exc}") from None


def review(trace_path: Path | list[Path], out: Path, *, dbc: Path | None = None, calibration=None, plots=True,
           bus_profile: str | None = None, secoc_key: Path | None = None, cycle=None, shift_schedule=None):
    """Review one trace; returns (summary, record). Writes summary.json, report.md, PNGs.
    ``cycle`` (plant_emulator.cycle.DriveCycle): the speed trace the run drove, for the cycle
    figures (the trace has the vehicle's speed, not the speed it was asked for);
    ``shift_schedule``: the schedule file whose hunting guard they count by (default: shipped)."""
    cal = load_calibration(calibration)
    key = load_key(secoc_key) if secoc_key is not None else None
    trace = read_trace(trace_path)
    trace_path = trace.path  # the file, or a rotated trace's first part (its format says how many)
    profile = get_profile(bus_profile or detect_profile(trace))
    db = _load_db(dbc) or profile.database()
    dec = decode_trace(trace, db, secoc_key=key)
    if dec.n_rows == 0:
        raise ValueError(f"trace {trace_path}: no frames of the DBC's messages")
    rec = build_record(dec, cal, {"controller": controller_of(dec), "scenario": None})
    summary = summarize(rec, phases=True)
    summary["mode"] = "review"
    summary["shift_completed"] = bool(summary["shift_completed"])
    summary["trace"] = {"path": str(trace_path), "format": trace.format, "frames": len(trace.frames),
                        "lines": trace.lines, "timebase": dec.timebase, "rows": dec.n_rows,
                        "start_timestamp": dec.t0, "plant_restarts_s": dec.plant_restarts,
                        "unknown_ids": dict(dec.unknown_ids), "malformed_frames": dec.codec.malformed_frames,
                        "non_data_frames": dict(dec.other_frames),
                        "damage": trace.damage.as_dict()}
    summary["bus_profile"] = profile.name
    summary["trace"]["resolution_ms"] = {m.name: m.cycle_time for m in db.messages if m.cycle_time}
    summary["secoc"] = secoc_stats(dec, key is not None)
    summary["messages"] = message_stats(dec, db)
    summary["e2e"] = e2e_stats(dec)
    summary["faults"] = faults_seen(trace, db=db, secoc_key=key)
    summary["fault_flags"] = fault_stats(dec)
    summary["bus_load"] = bus_load_stats(dec)
    summary["diagnostic_exchanges"] = diagnostic_exchanges(trace.frames, dec.t0 or 0.0)
    summary["xcp_exchanges"] = review_trace(trace.frames, cal, profile)  # by command and outcome, DAQ decoded
    summary["derived"] = {"clutch_b_energy": rec.meta["clutch_b_energy_from"], "phases": rec.meta["phase_notes"]}
    if cycle is not None:
        summary["cycle"], cycle_plant = _cycle(cycle, dec, rec, summary["shifts"], shift_schedule)
    summary["calibration"] = cal.source
    summary["definitions"] = REVIEW_DEFINITIONS
    out.mkdir(parents=True, exist_ok=True)
    figures = []
    if plots and cycle is not None:
        from hil_scripts.results.plots import plot_cycle
        plot_cycle(cycle, cycle_plant, summary["shifts"], out / "cycle.png", f"review of {trace_path.name}: {cycle.name}")
        figures.append("cycle.png")
    if plots:
        shifts = summary["shifts"] or [None]
        for i, sh in enumerate(shifts):
            name = f"shift_{i + 1}.png" if sh else "trace.png"
            title = (f"review of {trace_path.name}: shift {i + 1}" if sh else f"review of {trace_path.name}") + \
                    f" ({summary.get('controller') or 'controller ?'})"
            plot_shift(rec, sh, out / name, title)
            figures.append(name)
    summary["figures"] = figures
    (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2) + "\n")
    (out / "report.md").write_text(report_markdown(summary))
    return summary, rec


def _cycle(cycle, dec, rec, shifts: list[dict], shift_schedule) -> tuple[dict, dict]:
    """The cycle figures from the trace, as a run makes them from its nodes' logs."""
    from tcu.shift_schedule import load_shift_schedule
    sched = load_shift_schedule(shift_schedule)
    tcu, plant = cycle_logs(dec, rec)
    cy = cycle_figures(cycle, tcu, plant, sched.hunting_window_s, sched.hunting_pedal_band_pct)
    # the trace reaches the cycle's end (to its last 1 ms step)
    cy["completed"] = bool(len(tcu["t_s"]) and float(tcu["t_s"][-1]) >= cycle.duration_s - 2e-3)
    cy["all_shifts_completed"] = all_shifts_completed(shifts)
    cy["by_type"] = by_type(shifts)
    return cy, plant


def secoc_stats(dec, verified: bool) -> dict:
    """Per secured message: frames verified / rejected, or why nothing was verified."""
    vs = dec.codec.secoc_verifiers
    if not vs:
        return {"secured_messages": []}
    if not verified:
        return {"secured_messages": sorted(vs), "verified": False,
                "note": "no SecOC key given (--secoc-key): MACs cannot be verified; secured frames were E2E-checked only"}
    return {"secured_messages": sorted(vs), "verified": True,
            "by_message": {n: {k: v.counts[k] for k in ("verified", "mac_errors", "stale", "late", "resyncs")}
                           for n, v in vs.items()}}


def _clean(x):
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x
