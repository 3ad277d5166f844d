"""`tcu-hil monitor`: a live web page of any bus the other commands take (udp_multicast, vcan0,
real hardware). A passive node, like the recorder: it only listens and never sends, except
the DTC read (UDS 0x19) that you click on the page, and only with --allow-uds. It decodes
with the bus profile (and, with --secoc-key, verifies SecOC) and shows the last seconds as a
strip chart (slip against reference and error, pressures true and estimated, valve
currents, speeds, gear and throttle), the shift phase as a coloured band, the fault flags,
the E2E/SecOC counters, each message's frame rate against its DBC period and its bus load.

  tcu-hil monitor --interface socketcan --channel vcan0      then open http://127.0.0.1:5006/
  tcu-hil run --monitor                                      the same beside a run (docs/monitor.md)
  tcu-hil monitor --follow runs/x/trace.log                  a candump -L log as it grows

With --follow it reads a candump -L log as it is written (a recorder's journal, or
`candump -L vcan0 > f.log`) instead of the bus: `tcu-hil run --monitor` does so, so that its
monitor adds no socket to the bus. The bus options then serve only the DTC read.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from dbc.bus import add_bus_arguments, open_bus
from dbc.node.shell import add_profile_arguments, node_secoc_key, set_parent_death_signal

from hil_scripts.launch.config import DEFAULT_MONITOR_PORT


def add_parser(sub):
    p = sub.add_parser("monitor", help="live web page of a bus: strip chart, phase, flags, E2E, rates, DTCs",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--address", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this host only)")
    p.add_argument("--port", type=int, default=DEFAULT_MONITOR_PORT,
                   help=f"port (default {DEFAULT_MONITOR_PORT}; 0: any free one, printed)")
    p.add_argument("--allow-uds", action="store_true",
                   help="let the page read the DTCs (UDS 0x19 02/04 to 0x7E1) when you click: the only frames sent")
    p.add_argument("--window", type=float, default=20.0, help="seconds of the run kept for a page (default 20)")
    p.add_argument("--stats", type=Path, help="write the monitor's frame counts and CPU use here at the end (.json)")
    p.add_argument("--beside-realtime", action="store_true",
                   help="pin to the plant's CPU, off the TCU's, at nice 19 (as tcu-hil run does beside a realtime run)")
    p.add_argument("--follow", type=Path, metavar="FILE",
                   help="read this candump -L log as it grows instead of the bus (e.g. a run's trace.log)")
    p.add_argument("--listen-fd", type=int, help=argparse.SUPPRESS)  # a socket bound by tcu-hil run
    p.add_argument("--ready-file", type=Path, help=argparse.SUPPRESS)
    add_profile_arguments(p)
    add_bus_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import socket

    from dbc.node.hardening import enlarge_receive_buffer
    from dbc.profiles import get_profile

    from hil_scripts.monitor.listener import BusView
    from hil_scripts.monitor.server import MonitorState, bind, serve
    set_parent_death_signal()
    if not args.window > 1.0:
        raise ValueError(f"--window: expected more than 1 s, got {args.window:g}")
    profile = get_profile(args.bus_profile)
    key = node_secoc_key(args) if args.secoc_key is not None else None  # without: E2E only, as a review
    sock = socket.socket(fileno=args.listen_fd) if args.listen_fd is not None else bind(f"{args.address}:{args.port}")
    if args.follow is not None:
        from hil_scripts.monitor.follow import JournalFollower
        bus, desc = JournalFollower(args.follow), f"candump -L log {args.follow}, followed"
    else:
        bus, desc = open_bus(args, profile=profile)
        enlarge_receive_buffer(bus, 32 << 20)  # as the recorder's: a lockstep run outpaces a starved monitor
    view = BusView(profile, secoc_key=key, window_s=args.window)
    state = MonitorState(view, desc, allow_uds=args.allow_uds, bus_options=args)

    def started(url: str) -> None:
        print(f"tcu-hil monitor: {url} (bus {desc}; {'DTC read allowed' if args.allow_uds else 'sends nothing'})",
              flush=True)
        if args.beside_realtime:  # now, not before: imported and started at normal priority
            beside_realtime()
    try:
        serve(bus, state, sock, ready_file=args.ready_file, stats=args.stats, on_url=started)
    finally:
        bus.shutdown()
    print(f"tcu-hil monitor: stopped after {sum(view.frames.values())} frames", file=sys.stderr, flush=True)
    return 0


def beside_realtime() -> None:
    """Off the TCU's CPU, and below everything else on the plant's. At nice 0 there, the TCU
    waited up to 1.5 ms for its sample in 4 of 5 runs (BENCHMARKS.md); likely the monitor
    took CPU time from ksoftirqd, which delivers the plant's frames once the softirq budget
    is spent."""
    from dbc.node.hardening import allowed_cpu, harden
    harden("monitor", fifo_priority=None, cpu=allowed_cpu(0), lock_memory=False, dma_latency=False)
    os.nice(19)
