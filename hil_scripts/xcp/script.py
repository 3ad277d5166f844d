"""`python -m hil_scripts.xcp.script SCRIPT`: the XCP master of `tcu-hil run --xcp SCRIPT`, a
node on the run's bus with pyxcp as the master. It waits until the TCU answers CONNECT, then
runs the script's lines in order and writes each result as a JSON line to ``--out``, flushed
as it goes (also on SIGTERM). Lines (docs/xcp.md; '#' starts a comment):

    connect                      CONNECT, GET_ID EPK (checked against the map's)
    fetch-a2l                    GET_ID type 4 + UPLOAD: the A2L (compared with `tcu-hil a2l`'s)
    unlock                       GET_SEED/UNLOCK for CAL/PAG and DAQ (pyxcp's cond_unlock)
    read NAME                    SHORT_UPLOAD / UPLOAD of a MEASUREMENT or CHARACTERISTIC
    write NAME VALUE[,VALUE..]   SET_MTA + DOWNLOAD (refused: ok false, the error code)
    page ecu|xcp|all reference|working   SET_CAL_PAGE
    daq start NAME.. [--event E] dynamic DAQ list on event E (1ms, 10ms), started
    daq stop [FILE.mf4]          stop; samples to FILE (in --daq-dir) as MF4; gaps counted
    wait T                       until the TCU's clock (measurement tick) reaches T s
    disconnect
"""
from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
import time
from pathlib import Path

from dbc.bus import add_bus_arguments, open_bus
from dbc.messages import XCP_RESPONSE
from dbc.node.hardening import enlarge_receive_buffer
from dbc.node.shell import set_parent_death_signal
from dbc.profiles import add_profile_argument, get_profile

__all__ = ["parse_script", "execute", "main"]

COMMANDS = {"connect": (0, 0), "fetch-a2l": (0, 0), "unlock": (0, 0), "read": (1, 1), "write": (2, 2),
            "page": (2, 2), "daq": (1, 99), "wait": (1, 1), "disconnect": (0, 0)}


def parse_script(text: str, source: str = "script") -> list[tuple[int, list[str]]]:
    """(line number, words) per command; ValueError naming the line for a bad one."""
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        words = shlex.split(line, comments=True)
        if not words:
            continue
        cmd, args = words[0], words[1:]
        if cmd not in COMMANDS:
            raise ValueError(f"{source}:{n}: unknown command {cmd!r} (expected one of {', '.join(COMMANDS)})")
        lo, hi = COMMANDS[cmd]
        if not lo <= len(args) <= hi:
            raise ValueError(f"{source}:{n}: {cmd}: expected {lo}..{hi} arguments, got {len(args)}")
        if cmd == "wait":
            try:
                float(args[0])
            except ValueError:
                raise ValueError(f"{source}:{n}: wait: expected seconds, got {args[0]!r}") from None
        if cmd == "daq" and args[0] not in ("start", "stop"):
            raise ValueError(f"{source}:{n}: daq: expected start or stop, got {args[0]!r}")
        out.append((n, words))
    return out


def execute(session, words: list[str], daq_dir: Path, a2l_expected: str | None = None) -> dict:
    """One line's result: {'command', 'ok', ...}; a refusal by the slave is ok False, not an error."""
    from .mf4 import write_mf4
    from .session import XcpRefused, losses
    cmd, args = words[0], words[1:]
    r: dict = {"command": " ".join(words)}
    try:
        if cmd == "connect":
            r.update(session.connect())
            r["ok"] = r["epk_matches"]
        elif cmd == "fetch-a2l":
            text = session.fetch_a2l()
            (daq_dir / "fetched.a2l").write_text(text, encoding="utf-8")
            r.update(bytes=len(text), matches=a2l_expected is None or text == a2l_expected, ok=bool(text))
        elif cmd == "unlock":
            st = session.unlock()
            r.update(protection=st, ok=not st["calpag"] and not st["daq"])
        elif cmd == "read":
            e, v = session.read(args[0])
            r.update(name=e.name, values=v, unit=e.unit, ok=True)
        elif cmd == "write":
            e, v = session.write(args[0], [float(x) for x in args[1].split(",")])
            r.update(name=e.name, values=v, ok=True)
        elif cmd == "page":
            session.set_page(args[0], args[1])
            r.update(pages=session.pages(), ok=True)
        elif cmd == "wait":
            r.update(tcu_time_s=session.wait_until(float(args[0])), ok=True)
        elif cmd == "daq" and args[0] == "start":
            names, event = [a for a in args[1:] if not a.startswith("--")], "1ms"
            if "--event" in args:
                event = args[args.index("--event") + 1]
                names.remove(event)
            session.daq_start(names, event)
            r.update(names=session.daq_names, event=event, ok=True)
        elif cmd == "daq":
            d = session.daq_stop()
            ts = d["timestamps_s"]
            # gaps: events without a sample (a realtime TCU that skips a late tick samples none)
            r.update(samples=len(ts), gaps=losses(ts, d["period_s"]), span_s=round(ts[-1] - ts[0], 6) if ts else None,
                     ok=bool(ts))
            if len(args) > 1:
                r["file"] = str(write_mf4(daq_dir / args[1], d))
        elif cmd == "disconnect":
            session.x.disconnect()
            r["ok"] = True
    except XcpRefused as exc:
        r.update(ok=False, error=f"refused: {exc}")
    except (ValueError, TimeoutError) as exc:
        r.update(ok=False, error=str(exc))
    return r


def open_master_on_bus(args, policy=None):
    """pyxcp's Master on the bus that dbc.bus opens for ``args`` (udp_multicast: hop limit 0,
    a socket filter for 0x7F1), handed to pyxcp as its transport_layer_interface."""
    from .master import open_master, pyxcp_config
    prof = get_profile(args.bus_profile)
    bus, desc = open_bus(args, node="XCP_MASTER", receives=(XCP_RESPONSE,), profile=prof.name)
    enlarge_receive_buffer(bus, 16 << 20)  # DTOs queue here while pyxcp's listener is busy
    cfg = pyxcp_config(getattr(bus, "interface_name", None) or args.interface or "udp_multicast",
                       args.channel or "tcu", fd=prof.fd)
    return open_master(cfg, policy=policy, bus=bus), desc


def main(argv=None) -> int:
    set_parent_death_signal()
    p = argparse.ArgumentParser(prog="xcp_script", description=__doc__.splitlines()[0])
    p.add_argument("script", type=Path)
    p.add_argument("--out", type=Path, required=True, help="results, one JSON line per command")
    p.add_argument("--daq-dir", type=Path, default=Path("."), help="where 'daq stop FILE' and fetch-a2l write")
    p.add_argument("--ready-file", type=Path)
    p.add_argument("--start-timeout", type=float, default=60.0, help="give up if the TCU does not answer within (s)")
    p.add_argument("--command-timeout", type=float, default=2.0,
                   help="pyxcp's wait for a command's answer (s; `run --xcp` in lockstep: 10, a slow host's "
                        "TCU steps ~10 times a wall second there)")
    p.add_argument("--calibration", help="the TCU's calibration TOML (its memory map; default: the shipped one)")
    p.add_argument("--rt", action="store_true",
                   help="beside a realtime run: on the plant's CPU, not the TCU's, at nice -15 (the main thread "
                        "-16, above pyxcp's listener) where permitted")
    p.add_argument("--debug", action="store_true")
    add_bus_arguments(p)
    add_profile_argument(p)
    args = p.parse_args(argv)
    try:
        return _main(args)
    except Exception as exc:
        if args.debug or not isinstance(exc, (ValueError, OSError, TimeoutError)):
            raise
        print(f"xcp_script: error: {exc}", file=sys.stderr, flush=True)
        return 2


def _main(args) -> int:
    from tcu.calibration import load_calibration
    from tcu.xcp import a2l_for
    from tcu.xcp.memory_map import MemoryMap

    from .mf4 import warm_up
    from .session import DaqCollector, Session
    warm_up()  # asammdf's import takes a second or two: before the run, not at 'daq stop'
    commands = parse_script(args.script.read_text(encoding="utf-8"), str(args.script))
    # pyxcp's listener thread takes every DTO in Python: with the default 5 ms GIL interval the
    # main thread waited that long for each hand-over and a command took up to a second
    sys.setswitchinterval(1e-4)
    if args.rt:
        realtime_priority(-15)  # the threads pyxcp starts inherit it
    cal = load_calibration(args.calibration)
    mmap, expected = MemoryMap(cal), a2l_for(cal, get_profile(args.bus_profile))

    def _term(_s, _f):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)
    policy = DaqCollector([])
    cm, _desc = open_master_on_bus(args, policy)
    with open(args.out, "w") as out, cm as x:
        if args.ready_file:
            args.ready_file.touch()
        wait_for_slave(x, args.start_timeout, args.command_timeout)
        if args.rt:  # above the listener: at one priority it kept the GIL from this thread for seconds
            realtime_priority(-16, pin=False)
        session = Session(x, mmap, policy)
        try:
            for line, words in commands:
                r = execute(session, words, args.daq_dir, expected)
                r["line"], r["wall_s"] = line, round(time.time(), 6)
                out.write(json.dumps(r) + "\n")
                out.flush()
        except KeyboardInterrupt:
            pass
        finally:
            import resource
            ru = resource.getrusage(resource.RUSAGE_SELF)
            print(f"xcp_script: CPU {ru.ru_utime:.2f} s user, {ru.ru_stime:.2f} s system", file=sys.stderr, flush=True)
    return 0


def realtime_priority(nice: int, pin: bool = True) -> None:
    """A high normal priority (nice) for this thread (Linux: per thread), pinned off the TCU's
    CPU, where a Python process between the TCU's ticks leaves it cold caches. Not SCHED_RR:
    beside the plant's FIFO loop on that CPU, the master's DTO decoding (about half a CPU)
    pushed the real-time share past the kernel's 95 % (sched_rt_runtime_us), and the
    throttling stopped the plant for 30-50 ms once a second (docs/xcp.md)."""
    import os
    import threading

    from dbc.node.hardening import allowed_cpu, harden
    if pin:
        harden("xcp_script", fifo_priority=None, cpu=allowed_cpu(0), lock_memory=False, dma_latency=False)
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (OSError, AttributeError) as exc:
        print(f"xcp_script: warning: nice {nice} not permitted ({exc}); normal priority",
              file=sys.stderr, flush=True)


def wait_for_slave(x, timeout_s: float, command_timeout_s: float = 2.0) -> None:
    """CONNECT until the TCU answers (its loop runs), then DISCONNECT: the script starts clean."""
    from pyxcp.master.errorhandler import SystemExit as PyxcpSystemExit
    from pyxcp.types import XcpTimeoutError
    end = time.monotonic() + timeout_s
    x.transport.timeout = int(0.2 * 1e9)
    retried = False
    while True:
        try:
            x.connect()
            break
        except (XcpTimeoutError, PyxcpSystemExit):
            retried = True
            if time.monotonic() > end:
                raise TimeoutError(f"no answer from the TCU on 0x7F1 within {timeout_s:g} s") from None
    # under TCG an UPLOAD of the A2L went unanswered for 2 s; pyxcp's recovery (SYNCH, then
    # SET_MTA to the last address *it* set, not the one GET_ID had set) then read elsewhere
    x.transport.timeout = int(command_timeout_s * 1e9)
    if retried:
        n = drop_late_answers(x.transport)
        if n:
            print(f"xcp_script: dropped {n} late answer(s) to CONNECTs that had timed out", file=sys.stderr, flush=True)
    x.disconnect()


def drop_late_answers(t, quiet_s: float = 0.5, limit_s: float = 10.0) -> int:
    """A CONNECT that timed out here may still be answered (a slow host: under TCG the TCU's
    answer took longer than the 0.2 s retry period). pyxcp queues responses without matching
    them to requests: a late answer left in its queue is taken as the answer to the next
    command, and each command after it reads its predecessor's (the script's CONNECT read the
    DISCONNECT's 1-byte answer and pyxcp failed to parse it). The TCU answers the CONNECTs
    it holds within a step or two: wait until the queue has been still for ``quiet_s``, then
    empty it; the number dropped."""
    def size():
        with t.resQueue_condition:
            return len(t.resQueue)
    give_up = time.monotonic() + limit_s
    seen, still_until = size(), time.monotonic() + quiet_s
    while time.monotonic() < min(still_until, give_up):
        time.sleep(0.02)
        if (n := size()) != seen:
            seen, still_until = n, time.monotonic() + quiet_s
    with t.resQueue_condition:
        n = len(t.resQueue)
        t.resQueue.clear()
    return n


if __name__ == "__main__":
    sys.exit(main())
