"""The run's results, from what its processes left: the per-step logs and statistics under
nodes/ and the trace. summary.json (docs/summary.md has every key), shift.png and the lines
printed at the end."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from dbc.profiles import get_profile
from plant_emulator import load_scenario
from tcu.phases import ControllerKind

from hil_scripts.launch.printout import print_summary
from hil_scripts.nodes.recorder import trace_files
from hil_scripts.trace.reader import TraceError, read_trace
from hil_scripts.results.metrics import summarize
from hil_scripts.results.record import COLUMNS, RunRecord
from hil_scripts.xcp import run_hook as xcp_run

from hil_scripts.launch.config import RunConfig

NODES_DIR = "nodes"


def write_results(out: Path, cfg, bus_desc: str, wall_s: float, *, killed=(), restarted=(),
                  secoc_key: bytes | None = None) -> dict:
    """Build the summary, write summary.json and shift.png, print it; returns the summary."""
    summary, rec = build_summary(out, cfg, bus_desc, wall_s, killed=killed, restarted=restarted,
                                 secoc_key=secoc_key)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if not cfg.no_plots and rec is not None:
        from hil_scripts.results.plots import plot_shift
        first = summary["shifts"][0] if summary["shifts"] else None
        plot_shift(rec, first, out / "shift.png", f"{summary['scenario']} / {cfg.controller} ({cfg.mode}, CAN)")
        if cfg.drive_cycle is not None:
            summary["figures"] = cycle_plots(out, cfg, summary, rec)
            (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print_summary(summary, out)
    return summary


def cycle_plots(out: Path, cfg, summary: dict, rec: RunRecord) -> list[str]:
    """A cycle run's figures: cycle.png, and a detail figure of the first shift of each type
    (shift_TYPE.png), or of every shift with --plots all (shift_NNN_TYPE.png)."""
    from hil_scripts.results.plots import plot_cycle, plot_shift
    plant = load_npz(out / NODES_DIR / "plant.npz")
    names = [plot_cycle(cfg.drive_cycle, plant, summary["shifts"], out / "cycle.png",
                        f"{cfg.drive_cycle.name} / {summary['scenario']} / {cfg.controller} ({cfg.mode})").name]
    seen = set()
    for sh in summary["shifts"]:
        kind = sh.get("type") or "unknown"
        if cfg.plots != "all" and kind in seen:
            continue
        seen.add(kind)
        name = f"shift_{sh['index']:03d}_{kind}.png" if cfg.plots == "all" else f"shift_{kind}.png"
        plot_shift(rec, sh, out / name, f"shift {sh['index']}: {kind}, {sh['from_gear']}->{sh['to_gear']} at "
                                        f"{sh['shift_start_s']:.2f} s ({cfg.drive_cycle.name}, {cfg.mode})")
        names.append(name)
    return names


def load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def build_record(tcu: dict, plant: dict, meta: dict) -> RunRecord:
    """One row per TCU step: the TCU's outputs with the plant state of the sample it used."""
    idx = tcu["sample_step"].astype(int)
    steps = plant["step"].astype(int)
    pos = np.clip(np.searchsorted(steps, idx), 0, len(steps) - 1)
    ok = (steps[pos] == idx) & (idx >= 0)

    def P(name):
        v = plant[name][pos].astype(float)
        v[~ok] = np.nan
        return v
    cols = {
        "t_s": tcu["t_s"], "throttle_pct": P("throttle_pct"), "engine_speed_rad_s": P("engine_speed_rad_s"),
        "engine_torque_nm": P("engine_torque_nm"), "turbine_speed_rad_s": P("turbine_speed_rad_s"),
        "output_speed_rad_s": P("output_speed_rad_s"), "slip_rad_s": P("clutch_b_slip_rad_s"),
        "pressure_a_kpa": P("pressure_a_kpa"), "pressure_b_kpa": P("pressure_b_kpa"),
        "output_torque_nm": P("output_torque_nm"), "vehicle_accel_m_s2": P("vehicle_accel_m_s2"),
        "vehicle_speed_m_s": P("vehicle_speed_m_s"), "clutch_b_power_w": P("clutch_b_power_w"),
    }
    for c in ("valve_a_current_a", "valve_b_current_a", "phase", "gear", "target_gear", "slip_ref_rad_s",
              "slip_error_rad_s", "pressure_b_est_kpa", "pressure_b_des_kpa", "integral_state"):
        cols[c] = tcu[c].astype(float)
    out = {c: np.asarray(cols[c], dtype=float) for c in COLUMNS}
    if "shift_type" in tcu:  # TCU_Status.ShiftType (a log of before it has none)
        out["shift_type"] = tcu["shift_type"].astype(float)
    return RunRecord(out, meta)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def sensor_to_command_us(tcu: dict, plant: dict) -> dict:
    """TCU command send time minus the plant's send time of the speeds sample it used (µs):
    from just before the plant's send of PLANT_Speeds to just after the TCU's send of the
    TCU_ValveCmd computed from it, on the host's wall clock."""
    from dbc.node.loop import percentiles_us
    idx = tcu["sample_step"].astype(int)
    steps = plant["step"].astype(int)
    pos = np.clip(np.searchsorted(steps, idx), 0, len(steps) - 1)
    ok = (steps[pos] == idx) & (idx >= 0) & np.isfinite(tcu["cmd_wall_s"])
    lat = (tcu["cmd_wall_s"][ok] - plant["wall_s"][pos[ok]]) * 1e9
    return percentiles_us(lat, (50, 99, 99.9))


def build_summary(out: Path, a: RunConfig, bus_desc: str, wall_s: float, *, killed=(), restarted=(),
                  secoc_key: bytes | None = None) -> tuple[dict, RunRecord | None]:
    """The run summary. With a killed node (its npz/json never written) or a restarted plant
    (its steps count from 0 again) the per-sample metrics need both logs of one plant run: they
    are left out then (``metrics_unavailable``); `faults` and `frames` come from the trace and
    whatever statistics were written."""
    nodes = out / NODES_DIR
    tstats, pstats, rcounts = (_read_json(nodes / f"{n}.json") for n in ("tcu", "plant", "recorder"))
    prof = get_profile(a.bus_profile)
    files = trace_files(out / "trace.log", a.trace_formats)
    try:
        trace = read_trace(next(iter(files.values()), []))  # the parts of the first format kept
    except TraceError as exc:
        trace = exc
    if not rcounts and not isinstance(trace, Exception):  # a killed recorder: count what its trace holds
        names = {m.frame_id: m.name for m in prof.database().messages}
        rcounts = Counter(names.get(m.arbitration_id, f"0x{m.arbitration_id:X}") for m in trace.frames)
    params = load_scenario(a.scenario)
    meta = {"scenario": params.name, "controller": ControllerKind.parse(a.controller).label, "mode": a.mode}
    rec = None
    why = None
    if "plant" in restarted:
        why = "plant restarted (its steps count from 0 again)"
    elif not (nodes / "tcu.npz").exists() or not (nodes / "plant.npz").exists():
        why = "no per-step log of " + " and ".join(n for n in ("tcu", "plant") if not (nodes / f"{n}.npz").exists()) + \
            " (killed)"
    if why is None:
        tcu, plant = load_npz(nodes / "tcu.npz"), load_npz(nodes / "plant.npz")
        rec = build_record(tcu, plant, meta)
        summary = summarize(rec, phases=True)
    else:
        summary = {"scenario": params.name, "controller": meta["controller"], "shift_completed": False,
                   "shifts": [], "n_shifts": 0, "metrics_unavailable": why}
        for k in ("inertia_phase_s", "max_abs_slip_error_rad_s", "rms_slip_error_rad_s", "lockup_jerk_max_m_s3"):
            summary[k] = None
    summary["mode"] = a.mode
    summary["shift_completed"] = bool(summary["shift_completed"] and tstats.get("shift_completed"))
    summary["calibration"] = tstats.get("calibration")
    if tstats.get("diagnostics") is not None:
        summary["diagnostics"] = tstats["diagnostics"]
    if (nodes / "diag.jsonl").exists():
        summary["diag_script"] = [json.loads(ln) for ln in (nodes / "diag.jsonl").read_text().splitlines() if ln]
    xcp_run.summarize(summary, tstats, nodes)
    summary["wall_time_s"] = round(wall_s, 3)
    summary["bus"] = bus_desc
    summary["bus_profile"] = a.bus_profile
    loop = dict(tstats.get("loop", {}))
    loop["sensor_to_command_us"] = sensor_to_command_us(tcu, plant) if rec is not None else None
    loop["plant"] = pstats.get("loop")
    summary["loop"] = loop
    if rec is not None and a.drive_cycle is not None:
        from hil_scripts.results.cycle import all_shifts_completed, by_type, cycle_figures
        from tcu.shift_schedule import load_shift_schedule
        sched = load_shift_schedule(a.shift_schedule)
        cy = summary["cycle"] = cycle_figures(a.drive_cycle, tcu, plant, sched.hunting_window_s,
                                              sched.hunting_pedal_band_pct)
        # ran to the cycle's end (not a node's early end), every shift it started complete
        cy["completed"] = bool(tstats.get("end_reason") == "max duration"
                               and float(tcu["t_s"][-1]) >= a.duration_s - 2e-3)
        cy["all_shifts_completed"] = all_shifts_completed(summary["shifts"])
        cy["by_type"] = by_type(summary["shifts"])
    summary["frames"] = frames_table(tstats.get("frames", {}), pstats.get("frames", {}), rcounts)
    if rec is not None:
        # The plant outlives the TCU until the launcher stops it: the command timeout that
        # follows the TCU's normal end is the end of the run, not a fault.
        after = _deenergized_after(tcu, plant)
        row = summary["frames"].get("TCU_ValveCmd")
        if row is not None and after:
            row["timeouts"] = max(row["timeouts"] - after, 0)
            row["timeouts_after_tcu_end"] = after
    summary["end_reason"] = tstats.get("end_reason") or ("tcu killed" if "tcu" in killed else None)
    specs = a.fault_specs
    kills = a.kill_specs
    if specs or kills:
        inj = _read_json(nodes / "injector.json")
        summary["injected"] = {
            "specs": [sp.as_dict() for sp in specs], "seed": a.fault_seed,
            "kills": [vars(k) for k in kills], "killed": list(killed), "restarted": list(restarted),
            "by_tcu": tstats.get("injected"), "by_plant": pstats.get("injected"),
            "by_injector": inj.get("injected"), "events": inj.get("events")}
    summary["trace_files"] = [p.name for paths in files.values() for p in paths]
    # every fault the trace shows (also on a clean run: it should be empty then)
    from hil_scripts.trace.faults_seen import faults_seen
    try:
        if isinstance(trace, Exception):
            raise trace
        summary["faults"] = faults_seen(trace, until_tcu_end=tstats.get("end_reason") in
                                        ("shift completed", "max duration"), db=prof.database(),
                                        secoc_key=secoc_key)
    except Exception as exc:  # a damaged trace must not lose the rest of the summary
        summary["faults"] = [{"kind": "trace-unreadable", "message": str(exc), "first_detected_s": None,
                              "flag": None, "recovered_s": None}]
    return summary, rec


def _deenergized_after(tcu: dict, plant: dict) -> int:
    """Plant de-energize onsets after the TCU's last step (the run's end, not a fault)."""
    steps, deen = plant["step"], plant["deenergized"]
    used = tcu["sample_step"][np.isfinite(tcu["sample_step"])]
    if not len(used) or len(deen) < 2:
        return 0
    onsets = steps[1:][(deen[1:] > 0) & (deen[:-1] == 0)]
    return int(np.sum(onsets > used.max() + 1))


def frames_table(tframes: dict, pframes: dict, rcounts: dict) -> dict:
    """Per message: sent (by its sender), received / e2e_rejected / timeouts (at its receiver),
    in_trace (recorder)."""
    table: dict[str, dict] = {}
    for side in (tframes.get("messages", {}), pframes.get("messages", {})):
        for name, c in side.items():
            row = table.setdefault(name, {"sent": 0, "received": 0, "e2e_rejected": 0, "timeouts": 0,
                                          "out_of_range": 0, "secoc_rejected": 0})
            for k in row:
                row[k] += int(c.get(k, 0))
    for name, n in rcounts.items():
        table.setdefault(name, {"sent": 0, "received": 0, "e2e_rejected": 0, "timeouts": 0,
                                "out_of_range": 0, "secoc_rejected": 0})["in_trace"] = int(n)
    for row in table.values():
        row.setdefault("in_trace", 0)
    table = dict(sorted(table.items()))
    table["_tcu"] = {k: tframes.get(k) for k in ("unknown_frames", "malformed_frames", "clipped_values")}
    table["_plant"] = {k: pframes.get(k) for k in ("unknown_frames", "malformed_frames", "clipped_values")}
    return table
