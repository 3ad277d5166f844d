"""`tcu-hil replay`'s work: a trace through the TCU node again (hil_scripts.trace.replay),
written as replay.json and replay.png."""
from __future__ import annotations

import json
from pathlib import Path

from dbc.profiles import get_profile
from dbc.secoc import load_key
from tcu.calibration import load_calibration
from tcu.phases import ControllerKind

from hil_scripts.results.plots import plot_replay
from hil_scripts.trace.decode import decode_trace, detect_profile
from hil_scripts.trace.reader import read_trace
from hil_scripts.trace.record import controller_of
from hil_scripts.trace.replay import replay


def run_replay(trace_path: Path, out: Path, *, calibration=None, controller=None, mode="auto",
               timeout_periods=3, plots=True, bus_profile=None, secoc_key=None) -> dict:
    cal = load_calibration(calibration)
    trace = read_trace(trace_path)
    trace_path = trace.path  # the file, or a rotated trace's first part (its format says how many)
    profile = get_profile(bus_profile or detect_profile(trace))
    db = profile.database()
    key = load_key(secoc_key) if secoc_key is not None else None
    if profile.secured and key is None:
        raise ValueError(f"--secoc-key: trace {trace_path} is of bus profile {profile.name} (SecOC), expected "
                         "the run's key file to replay the TCU's MACs, got none")
    if controller is None:
        controller = controller_of(decode_trace(trace, db)) or "ofb-int"
    kind = ControllerKind.parse(controller)
    res = replay(trace, cal, kind, db, mode=mode, timeout_periods=timeout_periods, profile=profile,
                 secoc_key=key)
    rep = res.report()
    rep["bus_profile"] = profile.name
    rep["trace"] = {"path": str(trace_path), "format": trace.format, "frames": len(trace.frames),
                    "damage": trace.damage.as_dict()}
    out.mkdir(parents=True, exist_ok=True)
    if plots:
        rep["figure"] = plot_replay(res, out / "replay.png", f"replay of {trace_path.name} "
                                    f"({res.controller}, {Path(res.calibration).name}, {res.mode})").name
    (out / "replay.json").write_text(json.dumps(rep, indent=2) + "\n")
    return rep
