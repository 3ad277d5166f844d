"""`tcu-hil run --xcp SCRIPT`: an XCP master (hil_scripts.xcp.script, pyxcp) beside a run, as
``--diag`` runs a UDS tester. The launcher (hil_scripts.launch) calls these few functions;
the script's results and the TCU's XCP report go into summary.json."""
from __future__ import annotations

import json
from pathlib import Path

__all__ = ["add_argument", "check", "spawn", "summarize", "print_summary", "PROCESS"]

PROCESS = "xcp"


def add_argument(p) -> None:
    p.add_argument("--xcp", type=Path, metavar="SCRIPT",
                   help="run an XCP master script beside the run (pyxcp; connect, fetch-a2l, unlock, read, write, "
                        "page, daq start/stop, wait T; docs/xcp.md); its results go into summary.json")


def check(args) -> None:
    if getattr(args, "xcp", None) is None:
        return
    from .script import parse_script
    try:
        text = Path(args.xcp).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"--xcp {args.xcp}: cannot read: {exc.strerror or exc}") from None
    parse_script(text, str(args.xcp))


def spawn(args, nodes: Path, start_timeout: list[str], profile_argv: list[str]) -> tuple[str, list[str]]:
    """(module, argv) of the master process."""
    cal = ["--calibration", str(Path(args.calibration).resolve())] if getattr(args, "calibration", None) else []
    rt = [] if args.mode == "lockstep" or args.no_rt else ["--rt"]
    # lockstep: the TCU's pace is the host's (under TCG ~10 steps a wall second)
    rt += ["--command-timeout", "10"] if args.mode == "lockstep" else []
    return "hil_scripts.xcp.script", [str(Path(args.xcp).resolve()), "--out", str(nodes / "xcp.jsonl"),
                                      "--daq-dir", str(nodes.parent), *start_timeout, *profile_argv, *cal, *rt]


def summarize(summary: dict, tcu_stats: dict, nodes: Path) -> None:
    if tcu_stats.get("xcp") is not None:
        summary["xcp"] = tcu_stats["xcp"]
    f = nodes / "xcp.jsonl"
    if f.exists():
        summary["xcp_script"] = [json.loads(ln) for ln in f.read_text().splitlines() if ln]


def print_summary(s: dict) -> None:
    x = s.get("xcp") or {}
    if x.get("requests"):
        print(f"  xcp                   {x['requests']} commands ({x['errors']} errors); {x['dtos']} DTOs; "
              f"{len(x.get('calibration_writes') or [])} calibration writes")
    for r in s.get("xcp_script") or []:
        extra = {k: v for k, v in r.items() if k not in ("command", "ok", "line", "wall_s")}
        print(f"  xcp line {r.get('line')}: {r['command']}: {'ok' if r.get('ok') else 'FAILED'} {json.dumps(extra)[:160]}")


def bench_script(n_signals: int, duration_s: float) -> str:
    """`bench loop --xcp-daq N`: a master that runs one DAQ list of the first N measurements of
    the map on the 1 ms event from 0.5 s to a second before the end of the run."""
    from tcu.calibration import load_calibration
    from tcu.xcp.memory_map import MemoryMap
    names = [e.name for e in MemoryMap(load_calibration()).measurements][:n_signals]
    if not 1 <= n_signals <= len(names):
        raise ValueError(f"--xcp-daq: expected 1..{len(names)} signals, got {n_signals}")
    return (f"connect\nunlock\nwait 0.5\ndaq start {' '.join(names)} --event 1ms\n"
            f"wait {max(duration_s - 1.0, 1.0):g}\ndaq stop\ndisconnect\n")
