"""The process shell every node runs in (the TCU, the plant emulator, and the tooling's
recorder and injector): common arguments, the bus, signals, one-line errors, outputs.

- ``run_node(prog, parser, body, argv, wrap_bus)``: parse, open nothing yet, run
  ``body(args, wrap_bus)``; bad input or an unusable bus is one line on stderr (exit 2),
  with the traceback only under ``--debug``; Ctrl-C is exit 130. The process dies with its
  parent (no orphans if the launcher is killed).
- ``open_node_bus``: the bus as the command line says, its receive buffer enlarged, its
  filters set to the messages the node uses, and wrapped by ``wrap_bus`` when the launcher
  handed one in (e.g. a fault-injecting ``WrappingBus``).
- ``StopFlag``: SIGINT/SIGTERM end the loop; outputs are then written on every exit path.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Callable

import can

from ..bus import add_bus_arguments, open_bus
from ..profiles import add_profile_argument, get_profile
from ..secoc import load_key
from .hardening import enlarge_receive_buffer
from .loop import format_stats

__all__ = ["run_node", "StopFlag", "WrappingBus", "open_node_bus", "add_node_arguments", "wait_for_file",
           "write_outputs", "set_parent_death_signal", "last_frame_on_wire", "add_profile_arguments",
           "node_secoc_key"]

# wrap_bus(bus, node, mode) -> a bus (a WrappingBus around `bus`, or `bus` itself)
WrapBus = Callable[[can.BusABC, str, str], can.BusABC]


def set_parent_death_signal(sig: int = signal.SIGTERM) -> None:
    """Linux: get `sig` when the parent dies (no orphans if the launcher is killed)."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(sig))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class StopFlag:
    def __init__(self) -> None:
        self.stop = False
        self.signal: int | None = None
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._handler)

    def _handler(self, signum, _frame) -> None:
        self.stop = True
        self.signal = signum


class WrappingBus(can.BusABC):
    """A python-can bus that wraps another: receives and sends go through it, everything
    else (fileno, state, shutdown) is the wrapped bus's. Subclasses change what is sent.

    Optional capabilities a node may ask for: ``last_frame_on_wire(arbitration_id)``
    (whether the frame with that ID last handed to ``send`` went out, as it was or altered,
    when the wrapper holds back or drops some) and ``injection_report()`` (what the wrapper
    did, for the node's statistics)."""

    def __init__(self, bus: can.BusABC, **kwargs) -> None:
        self.wrapped = bus
        self.channel_info = f"wrapped {getattr(bus, 'channel_info', type(bus).__name__)}"
        super().__init__(channel=getattr(bus, "channel", None), **kwargs)

    def _recv_internal(self, timeout: float | None):
        return self.wrapped.recv(timeout), True  # the wrapped bus applied its own filters

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.wrapped.send(msg, timeout)

    def fileno(self) -> int:
        return self.wrapped.fileno()

    @property
    def state(self):
        return self.wrapped.state

    @property
    def protocol(self):
        return self.wrapped.protocol

    def shutdown(self) -> None:
        super().shutdown()
        self.wrapped.shutdown()


def last_frame_on_wire(bus: can.BusABC, arbitration_id: int) -> bool:
    """Whether the frame with this ID last sent on ``bus`` went on the wire (as it was or
    altered): False when a wrapping bus held it back or dropped it; True on a bus that does
    neither."""
    went = getattr(bus, "last_frame_on_wire", None)
    return bool(went(arbitration_id)) if callable(went) else True


def add_node_arguments(p: argparse.ArgumentParser, *, max_duration_s: float, start_help: str,
                       default_cpu: str) -> None:
    p.add_argument("--mode", default="realtime", choices=("realtime", "lockstep"))
    p.add_argument("--max-duration", type=float, default=max_duration_s,
                   help=f"stop after this many seconds of simulated time (default {max_duration_s:g})")
    p.add_argument("--log", type=Path, help="write the per-step log here (.npz)")
    p.add_argument("--stats", type=Path, help="write loop statistics and frame counters here (.json)")
    p.add_argument("--ready-file", type=Path, help="create this file once the bus is open")
    p.add_argument("--start-timeout", type=float, default=30.0, help=start_help)
    p.add_argument("--lockstep-timeout", type=float, default=10.0,
                   help="lockstep: give up after this long without a frame from the peer (s)")
    p.add_argument("--no-rt", action="store_true", help="do not request SCHED_FIFO/affinity/mlockall/cpu_dma_latency")
    p.add_argument("--cpu", type=int, help=f"pin the loop to this CPU (default: {default_cpu})")
    p.add_argument("--timeout-periods", type=int, default=3, help="E2E timeout in cycle times (default 3)")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    add_profile_arguments(p)
    add_bus_arguments(p)


def add_profile_arguments(p: argparse.ArgumentParser) -> None:
    """--bus-profile and --secoc-key (the key file: 32 hex digits, mode 0600)."""
    add_profile_argument(p)
    p.add_argument("--secoc-key", type=Path, metavar="FILE",
                   help="SecOC key file (32 hex digits, mode 0600); needed by profiles with SecOC")


def node_secoc_key(args) -> bytes | None:
    """The node's SecOC key: required by a profile with secured messages, refused by one without."""
    secured = get_profile(args.bus_profile).secured
    if args.secoc_key is None:
        if secured:
            raise ValueError(f"--secoc-key: bus profile {args.bus_profile} secures its control frames "
                             "(SecOC), expected a key file, got none")
        return None
    if not secured:
        raise ValueError(f"--secoc-key: bus profile {args.bus_profile} has no SecOC, expected no key")
    return load_key(args.secoc_key)


def check_node_arguments(args) -> None:
    if not args.max_duration > 0:
        raise ValueError(f"--max-duration: expected > 0 s, got {args.max_duration!r}")
    if args.timeout_periods < 1:
        raise ValueError(f"--timeout-periods: expected an integer >= 1, got {args.timeout_periods}")


def open_node_bus(args, node: str, receives, wrap_bus: WrapBus | None = None):
    """The node's bus (see module doc) and its one-line description."""
    bus, desc = open_bus(args, node=node, receives=receives, profile=getattr(args, "bus_profile", None))
    enlarge_receive_buffer(bus)
    if wrap_bus is not None:
        bus = wrap_bus(bus, node, args.mode)
    return bus, desc


def wait_for_file(path: Path | None, timeout_s: float, flag: StopFlag, what: str) -> bool:
    """Wait for `path` to exist (False: stopped by a signal meanwhile)."""
    t_end = time.monotonic() + timeout_s
    while path is not None and not path.exists():
        if flag.stop:
            return False
        if time.monotonic() > t_end:
            raise TimeoutError(f"no {what} {path} within {timeout_s:g} s of start")
        time.sleep(0.005)
    return True


def write_outputs(prog: str, args, log, report: dict) -> None:
    """Per-step log (.npz), statistics (.json) and the statistics' summary lines on stderr:
    what every node leaves behind, also on SIGTERM."""
    if getattr(args, "log", None) and log is not None:
        log.save(args.log)
    if getattr(args, "stats", None):
        args.stats.write_text(json.dumps(report, indent=2) + "\n")
    if "loop" in report:
        print(format_stats(prog, report["loop"]), file=sys.stderr, flush=True)


def run_node(prog: str, parser: argparse.ArgumentParser, body, argv: list[str] | None = None,
             wrap_bus: WrapBus | None = None) -> int:
    """Entry point of a node process (see module doc); ``body(args, wrap_bus)`` -> exit code."""
    set_parent_death_signal()
    args = parser.parse_args(argv)
    try:
        return body(args, wrap_bus)
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError, TimeoutError) as exc:
        if getattr(args, "debug", False):
            raise
        print(f"{prog}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    finally:
        # Outputs are written. Python's shutdown puts SIGTERM back to its default action, so
        # the launcher's stop arriving now would turn this clean exit into -15: ignore it.
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
