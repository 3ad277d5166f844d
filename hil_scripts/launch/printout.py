"""The lines `tcu-hil run` prints at the end of a run."""
from __future__ import annotations

from pathlib import Path

from hil_scripts.results.cycle import cycle_line
from hil_scripts.results.format import fmt as _fmt
from hil_scripts.uds.commands import format_result
from hil_scripts.xcp import run_hook as xcp_run


def frame_timeouts(summary: dict) -> dict:
    """Timeouts the receiving nodes counted, per message (only those with any)."""
    return {n: r["timeouts"] for n, r in summary["frames"].items() if not n.startswith("_") and r.get("timeouts")}


def print_summary(s: dict, out: Path) -> None:
    lp = s.get("loop", {})
    print(f"scenario {s['scenario']}  controller {s['controller']}  mode {s['mode']}")
    print(f"  shift completed       {s['shift_completed']}")
    print(f"  inertia phase         {_fmt(s['inertia_phase_s'], 3)} s")
    print(f"  max |slip error|      {_fmt(s['max_abs_slip_error_rad_s'])} rad/s")
    print(f"  RMS slip error        {_fmt(s['rms_slip_error_rad_s'])} rad/s")
    print(f"  lock-up jerk max      {_fmt(s['lockup_jerk_max_m_s3'], 1)} m/s^3")
    wl, cp = lp.get("wake_lateness_us") or {}, lp.get("compute_us") or {}
    if s["mode"] == "lockstep":  # virtual time: how fast it stepped, not how it kept time
        print(f"  TCU loop              ticks {lp.get('ticks')}  realtime factor {lp.get('realtime_factor')} "
              f"(simulated s per wall s of stepping)")
    else:
        print(f"  TCU loop              ticks {lp.get('ticks')} overruns {lp.get('overruns')} "
              f"({lp.get('overruns_off_cpu')} off CPU) "
              f"lateness p50/p99/max {wl.get('p50')}/{wl.get('p99')}/{wl.get('max')} us  "
              f"compute p50/p99/max {cp.get('p50')}/{cp.get('p99')}/{cp.get('max')} us")
        sc = lp.get("sensor_to_command_us") or {}
        print(f"  sensor->command       p50 {sc.get('p50')} p99 {sc.get('p99')} max {sc.get('max')} us")
        print(f"  timeouts              {frame_timeouts(s) or 'none'}")
    if s.get("cycle"):
        print("  " + cycle_line(s["cycle"]))
    rej = sum(r.get("e2e_rejected", 0) for n, r in s["frames"].items() if not n.startswith("_"))
    print(f"  E2E rejected frames   {rej}")
    if s.get("bus_profile") not in (None, "classic-1m"):
        srej = sum(r.get("secoc_rejected", 0) for n, r in s["frames"].items() if not n.startswith("_"))
        print(f"  bus profile           {s['bus_profile']}; SecOC rejected frames {srej}")
    if s.get("metrics_unavailable"):
        print(f"  metrics               unavailable: {s['metrics_unavailable']}")
    dg = s.get("diagnostics") or {}
    if dg.get("requests") or dg.get("dtcs"):
        print(f"  diagnostics           {dg.get('requests')} requests ({dg.get('negative_responses')} negative); "
              f"DTCs {dg.get('dtcs') or 'none'}")
    for r in s.get("diag_script") or []:
        print(f"  diag line {r.get('line')}: " + format_result(r).replace("\n", "\n    "))
    xcp_run.print_summary(s)
    for f in s.get("faults", [])[:20]:
        rec = "-" if f.get("recovered_s") is None else f"{f['recovered_s']:.3f}"
        first = "-" if f.get("first_detected_s") is None else f"{f['first_detected_s']:.3f}"
        print(f"  fault seen            {f['kind']:<18} {f['message']:<24} first {first} s  recovered {rec} s  "
              f"x{f.get('count', 1)}  [{f['flag']}]")
    nvm = dg.get("nvm")
    files = s.get("trace_files") or ["no trace"]
    trace = ", ".join(files) if len(files) <= 3 else f"{files[0]} ... {files[-1]} ({len(files)} files)"
    plots = sorted(p.name for p in Path(out).glob("*.png"))  # none with --no-plots; a cycle's several
    plots = ", ".join(plots) if len(plots) <= 3 else f"{plots[0]} ... ({len(plots)} plots)"
    print(f"  written to {out}/: {trace}, summary.json" + (f", {plots}" if plots else "")
          + (f"; DTC memory {nvm}" if nvm else ""))
