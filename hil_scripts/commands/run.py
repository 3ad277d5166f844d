"""`tcu-hil run`: the virtual HIL run. Starts the plant emulator, the TCU and a recorder as
separate processes talking only over CAN, runs the drive-away 1->2 upshift and writes
DIR/trace.log (candump -L; --trace-format mf4, blf, asc or several, --rotate SIZE|DURATION),
DIR/summary.json (schema of `tcu-hil sim` + mode, loop, frames)
and DIR/shift.png.

--monitor [[HOST:]PORT] serves a live page of the bus beside the run (tcu-hil monitor; the
URL is printed). Ctrl-C stops the run at any time; the trace, summary and plots are then
written for what ran (exit code 130).

Bus: --interface/--channel (or python-can's config) are used as named. Otherwise socketcan
vcan0 if it exists, else udp_multicast (hop_limit 0) on a group/port chosen for this run and,
when this process may create one (root, `unshare -n`), all three processes in one private
network namespace, so nothing leaves the host.

Lockstep: the plant advances one 1 ms step only when the TCU's command for the previous step
arrived; the result reproduces `tcu-hil sim` up to the DBC's quantization of the signals.

Faults (--fault SPEC, repeatable; times in simulated time, PLANT_Time.SimTime):
  drop:MSG:P[@T[+D]]         drop frames with probability P      e.g. drop:PLANT_Speeds:0.05
  corrupt-crc:MSG:P[@T[+D]]  bad E2E CRC with probability P      e.g. corrupt-crc:PLANT_Speeds:0.01
  delay:MSG:Dms[@T[+D]]      hold frames for D                   e.g. delay:TCU_ValveCmd:3ms
  freeze-counter:MSG@T[+D]   alive counter stuck, CRC valid      e.g. freeze-counter:TCU_ValveCmd@2.9s
  stop:MSG@T[+D]             no frames                           e.g. stop:PLANT_Speeds@2.95s+50ms
  nan:MSG.SIGNAL[@T[+D]]     all-ones (out-of-range) value, CRC+counter valid; @T alone: one frame
                                                                 e.g. nan:PLANT_Speeds.TurbineSpeed@3.0s
  dlc:MSG:N[@T[+D]]          wrong DLC N; @T alone: one frame    e.g. dlc:PLANT_Speeds:4@3.0s
  flood:ID:R/s[@T[+D]]       third node floods ID at R/s         e.g. flood:0x000:1000/s
  unknown-id:ID:R/s[@T[+D]]  third node sends an ID not in the DBC  e.g. unknown-id:0x7FF:100/s
  spoof:MSG[:R/s][@T[+D]]    third node sends MSG with bad CRC / stale counter (1.2 A currents)
                                                                 e.g. spoof:TCU_ValveCmd@2.9s+200ms
No @: the whole run; @T: from T to the end. --kill NODE@T / --restart NODE@T (tcu, plant;
realtime only). The expected reaction to each fault: docs/faults.md. summary.json gets
`faults` (every fault seen in the trace, with detection and recovery time) and `injected`.
In lockstep, PLANT_Time and TCU_Debug pace the steps and take no faults; a step whose
PLANT_Speeds is kept off the wire is stepped by the TCU on the next PLANT_Time.
"""
from __future__ import annotations

import argparse
import os
import sys

from hil_scripts.launch.bus_choice import choose_bus, netns_refusal, run_in_netns
from hil_scripts.launch.config import RunConfig, add_run_arguments


def add_parser(sub):
    p = sub.add_parser("run", help="virtual HIL run: plant, TCU and recorder processes over CAN",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    return run_config(RunConfig.from_args(args))


def run_config(cfg: RunConfig) -> int:
    """The whole run: checks, the bus (and namespace), the numba cache, the processes."""
    cfg.validate()
    monitor = None
    if not cfg.inside_netns and cfg.monitor is not None:
        monitor = listen_for_monitor(cfg.monitor)
    bus = choose_bus(cfg.bus, inside_netns=cfg.inside_netns)
    if bus.wants_netns and not cfg.inside_netns and not cfg.no_netns:
        reason = netns_refusal()
        if reason is None:  # the inner run says which bus, and fills the numba cache
            return run_in_netns(cfg.self_argv(), bus.env, pass_fds=(monitor.fileno(),) if monitor else ())
        print(f"tcu-hil run: no private network namespace ({reason}); udp_multicast hop_limit 0 keeps frames "
              "on this host", file=sys.stderr)
    compile_cores()
    where = ", in a private network namespace" if cfg.inside_netns else ""
    print(f"tcu-hil run: bus: {bus.description}{where}", flush=True)
    os.environ.update(bus.env)
    # imported here: the launcher that only re-executes in a namespace (above) does without
    # the supervisor's and the summary's imports (0.8 s of every run's start)
    from hil_scripts.launch.supervisor import HilRun
    return HilRun(cfg, bus).execute()


def listen_for_monitor(address: str):
    """The monitor's listening socket, bound here, in the host's network namespace (where a
    browser reaches it), and handed to the monitor node (which may run in the run's private
    namespace) through MONITOR_FD_ENV. Prints the URL."""
    from hil_scripts.launch.supervisor import MONITOR_FD_ENV
    from hil_scripts.monitor.server import bind, url_of
    sock = bind(address)
    os.set_inheritable(sock.fileno(), True)
    os.environ[MONITOR_FD_ENV] = str(sock.fileno())
    print(f"tcu-hil run: monitor at {url_of(sock)}", flush=True)
    return sock


def compile_cores() -> None:
    """Compile the plant's and the TCU's cores (or load them from numba's cache) here, once,
    before any node starts: the nodes then load them from the cache at start-up, and a
    fresh clone's first run compiles in one process instead of two side by side. Skipped
    when an earlier warm of the same sources left its stamp (hil_scripts.sim.warm)."""
    from hil_scripts.sim.warm import warm_cores
    t = warm_cores(if_stale=True)
    if t > 3.0:
        print(f"tcu-hil run: compiled the plant and TCU cores in {t:.0f} s (cached for later runs)", flush=True)
