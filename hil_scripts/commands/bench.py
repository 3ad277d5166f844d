"""`tcu-hil bench loop`: benchmark (not a test) of the 1 ms loops.

Runs the plant and the TCU in realtime mode for --duration seconds (the TCU keeps running after
the shift) and, in the same run, `cyclictest` (Debian rt-tests) at 1000 µs where installed;
prints both wake-lateness distributions and their ratio, each node's compute time per tick
and where it went (receive + decode, logic or model, encode + send, logging), overruns and
timeouts, and the sensor-to-command latency over the bus (plant sends PLANT_Speeds -> TCU
sends the TCU_ValveCmd computed from it). Same bus choice as `tcu-hil run`.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from dbc.bus import add_bus_arguments
from dbc.node.hardening import allowed_cpu
from dbc.profiles import add_profile_argument
from tcu.phases import CONTROLLERS

from hil_scripts.launch.bus_choice import choose_bus, netns_refusal, run_in_netns
from hil_scripts.launch.config import RunConfig
from hil_scripts.launch.printout import frame_timeouts
from hil_scripts.launch.supervisor import HilRun
from hil_scripts.results.format import fmt


def add_parser(sub):
    p = sub.add_parser("bench", help="benchmarks: `bench loop` (TCU 1 ms loop vs cyclictest), `bench rotate` (hour-scale rotation)", description=__doc__)
    bsub = p.add_subparsers(dest="bench", required=True)
    lp = bsub.add_parser("loop", help="TCU loop lateness vs cyclictest, sensor-to-command latency", description=__doc__)
    lp.add_argument("--duration", type=float, default=10.0, help="seconds to run (default 10)")
    lp.add_argument("--out", type=Path, default=Path("runs/bench"), help="output directory")
    lp.add_argument("--scenario", default="nominal")
    lp.add_argument("--controller", default="ofb-int", choices=CONTROLLERS)
    lp.add_argument("--no-cyclictest", action="store_true", help="do not run cyclictest")
    lp.add_argument("--tester-hz", type=float, default=0.0,
                    help="a UDS tester beside the run reading live-data DIDs at this rate (e.g. 100); its "
                         "response times are printed")
    lp.add_argument("--xcp-daq", type=int, default=0, metavar="N",
                    help="an XCP master beside the run with a 1 ms DAQ list of N signals (docs/xcp.md)")
    lp.add_argument("--no-netns", action="store_true")
    lp.add_argument("--no-rt", action="store_true")
    add_profile_argument(lp)
    lp.add_argument("--inside-netns", action="store_true", help=argparse.SUPPRESS)
    add_bus_arguments(lp)
    lp.set_defaults(func=run)
    from hil_scripts.commands import bench_rotate
    bench_rotate.add_to(bsub)


def run(args) -> int:
    if not args.duration > 0:
        raise ValueError(f"--duration: expected > 0 s, got {args.duration}")
    base = RunConfig.from_args(args)
    bus = choose_bus(base.bus, inside_netns=args.inside_netns)
    if bus.wants_netns and not args.inside_netns and not args.no_netns and netns_refusal() is None:
        argv = [sys.executable, "-m", "hil_scripts.cli", "bench", "loop", "--duration", str(args.duration),
                "--out", str(args.out.resolve()), "--scenario", args.scenario, "--controller", args.controller,
                "--bus-profile", args.bus_profile,
                "--inside-netns"] + (["--no-cyclictest"] if args.no_cyclictest else []) + \
               (["--no-rt"] if args.no_rt else []) + \
               (["--tester-hz", str(args.tester_hz)] if args.tester_hz else []) + \
               (["--xcp-daq", str(args.xcp_daq)] if args.xcp_daq else []) + base.bus_argv()
        return run_in_netns(argv, bus.env)
    os.environ.update(bus.env)
    print(f"tcu-hil bench loop: bus: {bus.description}{', in a private network namespace' if args.inside_netns else ''}")
    args.out.mkdir(parents=True, exist_ok=True)
    cyc = _start_cyclictest(args) if not args.no_cyclictest else None
    # the TCU keeps running after the shift; a profile with SecOC gets a random key for the run
    cfg = base.replace(mode="realtime", max_duration=args.duration, after_shift=-1.0, no_plots=True)
    tmp = None
    if args.tester_hz:
        import tempfile
        tmp = tempfile.TemporaryDirectory(prefix="tcu-hil-bench-")
        poll = Path(tmp.name) / "poll.txt"
        # from 0.5 s on, for all but the last second: the tester's load over the steady part of
        # the run; five live-data DIDs, a 19-byte response: first frame, the tester's flow
        # control, two consecutive frames
        poll.write_text(f"wait 0.5\npoll {args.tester_hz:g} {max(args.duration - 1.5, 0.5):g} "
                        "turbine_speed clutch_b_slip shift_phase pressure_b_est current_gear\n")
        cfg = cfg.replace(diag=poll)
    if args.xcp_daq:
        from hil_scripts.xcp.run_hook import bench_script
        tmp = tmp or __import__("tempfile").TemporaryDirectory(prefix="tcu-hil-bench-")
        script = Path(tmp.name) / "xcp.txt"
        script.write_text(bench_script(args.xcp_daq, args.duration))
        cfg = cfg.replace(xcp=script)
    try:
        HilRun(cfg, bus).execute()
    finally:
        cyc_stats = _finish_cyclictest(cyc)
        if tmp is not None:
            tmp.cleanup()
    summary = json.loads((args.out / "summary.json").read_text())
    result = report(summary["loop"], cyc_stats)
    timeouts = frame_timeouts(summary)
    # The trace's view too: a sender gap the receivers' monitors tolerated (or did not see)
    gaps = {f["message"]: f["count"] for f in summary.get("faults", []) if f["kind"] == "timeout"}
    print(f"  timeouts (receivers)     {timeouts or 'none'}")
    print(f"  timeouts (trace)         {gaps or 'none'}")
    result["timeouts"], result["trace_timeouts"] = timeouts, gaps
    polls = [r for r in summary.get("diag_script") or [] if r.get("command") == "poll"]
    if args.tester_hz:
        p = polls[0] if polls else {}
        rm = p.get("response_ms") or {}
        print(f"  tester {args.tester_hz:g} Hz            {p.get('requests')} requests at {p.get('rate_hz')} Hz, "
              f"{p.get('timeouts')} unanswered; response p50 {rm.get('p50')} p99 {rm.get('p99')} "
              f"max {rm.get('max')} ms")
        result["tester"] = p or None
    if args.xcp_daq:
        x = (summary.get("xcp") or {}).get("daq_lists") or [{}]
        print(f"  xcp DAQ {args.xcp_daq} signals      {x[0].get('samples')} samples, "
              f"{(summary.get('xcp') or {}).get('dtos')} DTOs")
        result["xcp"] = {"signals": args.xcp_daq, "daq_lists": x, "script": summary.get("xcp_script")}
    (args.out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"  written to {args.out}/bench.json")
    return 0 if not timeouts and not gaps else 1


def _start_cyclictest(args):
    exe = shutil.which("cyclictest")
    if exe is None:
        print("tcu-hil bench loop: cyclictest not installed (Debian: apt-get install rt-tests); TCU loop only",
              file=sys.stderr)
        return None
    loops = int(args.duration * 1000) + 1000  # a little longer than the TCU run (start-up)
    cmd = [exe, "-q", "-m", "-i", "1000", "-l", str(loops), "-h", "20000", "-t", "1"]
    if not args.no_rt:
        # On the TCU's CPU, just above its SCHED_FIFO 80: the platform's wake-up latency on
        # that CPU under the same load (a host that preempts a busy vCPU delays both), not
        # the TCU's compute time
        cmd += ["-p", "81", "-a", str(allowed_cpu(-1) or 0)]  # the TCU's default CPU
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish_cyclictest(proc) -> dict | None:
    if proc is None:
        return None
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    hist = []
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)\s*$", line)
        if m:
            hist.append((int(m.group(1)), int(m.group(2))))
    mx = re.search(r"# Max Latencies:\s+(\d+)", out)
    if not hist:
        return {"error": (err.strip().splitlines() or ["no histogram"])[-1]}
    us = np.array([h[0] for h in hist], dtype=float)
    n = np.array([h[1] for h in hist], dtype=float)
    cdf = np.cumsum(n) / max(n.sum(), 1)

    def pct(q):
        return float(us[np.searchsorted(cdf, q / 100.0)])
    over = re.search(r"# Histogram Overflows:\s+(\d+)", out)
    return {"samples": int(n.sum()), "p50": pct(50), "p99": pct(99), "p99_9": pct(99.9),
            "max": float(mx.group(1)) if mx else float(us[n > 0].max()),
            "overflows": int(over.group(1)) if over else None, "resolution_us": 1}


def report(loop: dict, cyc: dict | None) -> dict:
    tl = loop.get("wake_lateness_us", {})
    print(f"TCU loop: ticks {loop.get('ticks')}, overruns {loop.get('overruns')} "
          f"({loop.get('overruns_off_cpu')} explained off CPU), skipped {loop.get('skipped_deadlines')}")
    for name, lp in (("TCU", loop), ("plant", loop.get("plant") or {})):
        off = lp.get("off_cpu") or {}
        print(f"  {name} kept off its CPU: {off.get('total_ms')} ms in all, longest {off.get('max_us')} us, "
              f"{off.get('ticks_over_span')} ticks over {off.get('span_us')} us")
    print(f"  {'wake lateness [us]':24s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s}")
    keys = ("p50", "p99", "p99_9", "max")
    print(f"  {'TCU loop':24s} " + " ".join(f"{fmt(tl.get(k), 1):>8s}" for k in keys))
    ratio = None
    if cyc and "error" not in cyc:
        print(f"  {'cyclictest (1000 us)':24s} " + " ".join(f"{fmt(cyc.get(k), 1):>8s}" for k in keys))
        ratio = {k: (round(tl[k] / cyc[k], 2) if tl.get(k) is not None and cyc.get(k) else None) for k in keys}
        print(f"  {'ratio TCU / cyclictest':24s} " + " ".join(f"{fmt(ratio[k], 1):>8s}" for k in keys))
    elif cyc:
        print(f"  cyclictest: {cyc['error']}")
    plant = loop.get("plant") or {}
    within = ("codec", "secoc_tick", "secoc")
    for name, lp, parts in (("TCU", loop, ("rx", "logic", "tx", "log", "idle", "busy") + within),
                            ("plant", plant, ("rx", "model", "tx", "log", "idle", "busy") + within)):
        cp, bd = lp.get("compute_us") or {}, lp.get("breakdown_us") or {}
        print(f"  {name + ' compute per tick [us]':30s} p50 {fmt(cp.get('p50'), 1)} p99 {fmt(cp.get('p99'), 1)} "
              f"max {fmt(cp.get('max'), 1)}   overruns {lp.get('overruns')} ({lp.get('overruns_off_cpu')} off CPU) "
              f"of {lp.get('ticks')} ticks, "
              f"skipped {lp.get('skipped_deadlines')}")
        for part in parts:
            if part in within and part not in bd:
                continue  # no SecOC in this profile
            d = bd.get(part) or {}
            label = {"rx": "receive + decode", "logic": "logic", "model": "model", "tx": "encode + send",
                     "log": "logging", "idle": "(idle time: receive, review)",
                     "busy": "(busy per ms: tick + idle)",
                     "codec": "(of which codec, per ms)", "secoc_tick": "(of which SecOC, in the tick)",
                     "secoc": "(of which SecOC, per ms)"}[part]
            print(f"    {label:28s} p50 {fmt(d.get('p50'), 1)} p99 {fmt(d.get('p99'), 1)} max {fmt(d.get('max'), 1)}")
    sc = loop.get("sensor_to_command_us", {}) or {}
    print(f"  sensor->command [us]     p50 {fmt(sc.get('p50'), 1)} p99 {fmt(sc.get('p99'), 1)} max {fmt(sc.get('max'), 1)}")
    return {"tcu_loop": loop, "cyclictest": cyc, "ratio": ratio}

