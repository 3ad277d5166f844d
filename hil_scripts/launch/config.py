"""What a `tcu-hil run` is asked to do: one frozen dataclass, built from the command line, and
able to write its own command line again (for the re-exec inside a network namespace).

Each option is written once, in OPTIONS: the parser, the dataclass fields and the child argv
are all made from it, so an option cannot be added to one and forgotten in another.
"""
from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from dbc.bus import add_bus_arguments
from dbc.profiles import DEFAULT_PROFILE, add_profile_argument
from tcu.phases import CONTROLLERS

DEFAULT_MONITOR_PORT = 5006  # Bokeh's

# The bus options of dbc.bus.add_bus_arguments, handed to every node as given.
BUS_KEYS = ("interface", "channel", "bitrate", "udp_hop_limit", "udp_port", "f_clock")


@dataclass(frozen=True)
class Option:
    """One command-line option of `tcu-hil run`: its field, its flag and argparse's keywords.
    ``path``: resolved to an absolute path in the child argv (the child may run elsewhere)."""
    name: str
    flag: str
    kwargs: dict
    path: bool = False


def _opt(name: str, flag: str | None = None, *, path: bool = False, **kwargs) -> Option:
    return Option(name, flag or "--" + name.replace("_", "-"), kwargs, path)


OPTIONS: tuple[Option, ...] = (
    _opt("scenario", default="nominal", help="shipped scenario name (nominal, heavy, light) or a TOML file"),
    _opt("controller", default="ofb-int", choices=CONTROLLERS),
    _opt("mode", default="lockstep", choices=("realtime", "lockstep")),
    _opt("calibration", path=True, help="TCU calibration TOML (default: the shipped one)"),
    _opt("out", path=True, type=Path, default=Path("runs/hil"), help="output directory"),
    _opt("max_duration", type=float, help="give up after this many seconds of run time (default 12 s; with --cycle "
                                          "the cycle's length)"),
    _opt("after_shift", type=float, default=0.6, help="keep running this long after lock-up (s)"),
    _opt("no_plots", action="store_true", help="skip the PNG plots"),
    _opt("plots", default="first", choices=("first", "all"),
         help="with --cycle: a detail figure of the first shift of each type (default), or of every shift"),
    _opt("no_netns", action="store_true", help="never create a private network namespace"),
    _opt("no_rt", action="store_true", help="no SCHED_FIFO/affinity/mlockall in the processes"),
    _opt("fault", action="append", default=[], metavar="SPEC",
         help="inject a fault on the wire (grammar above, docs/faults.md); repeatable"),
    _opt("fault_seed", type=int, default=0, help="seed of the random faults (default 0)"),
    _opt("kill", action="append", default=[], metavar="NODE@T",
         help="SIGKILL tcu or plant at SimTime T (realtime only); repeatable"),
    _opt("restart", action="append", default=[], metavar="NODE@T",
         help="start a killed node again at SimTime T (realtime only)"),
    _opt("after_kill", type=float, default=0.5,
         help="a killed TCU not restarted: end the run this long after the kill (s)"),
    _opt("diag", path=True, type=Path, metavar="SCRIPT",
         help="run a tester script beside the run (tcu-hil diag commands, one per line, and 'wait T'; "
              "docs/diagnostics.md); its results go into summary.json"),
    _opt("nvm", path=True, type=Path, metavar="FILE",
         help="the TCU's DTC memory (default: OUT/dtc_memory.json, kept from run to run as an ECU keeps it "
              "from one ignition cycle to the next)"),
    _opt("xcp", path=True, type=Path, metavar="SCRIPT",
         help="run an XCP master script beside the run (pyxcp; connect, fetch-a2l, unlock, read, write, page, "
              "daq start/stop, wait T; docs/xcp.md); its results go into summary.json"),
    _opt("driver", action="store_true",
         help="a bus with the driver's frame: the plant process sends DRIVER_Demand as the rest of the vehicle "
              "(the scenario's throttle as the pedal) and the TCU takes the pedal and selector from it "
              "(docs/architecture.md)"),
    _opt("cycle", metavar="NAME|FILE",
         help="drive a drive cycle with the plant's driver model: a shipped one (urban, nedc) or a CSV file "
              "time_s,speed_kmh[,grade_deg]; implies --driver, and the run lasts the cycle, every shift "
              "included (docs/drive-cycles.md)"),
    _opt("shift_schedule", path=True, type=Path, metavar="FILE",
         help="the TCU's shift schedule TOML (default: the shipped one; docs/shift-schedule.md)"),
    _opt("secoc_key", path=True, type=Path, metavar="FILE",
         help="SecOC key file for profiles with SecOC (32 hex digits, mode 0600; default: a random key made "
              "for this run and handed to the nodes in a private file)"),
    _opt("trace_format", default="log", metavar="FMT[,FMT]",
         help="trace formats to write: log (candump -L, the default), mf4 (ASAM MDF 4 bus logging, the DBC "
              "attached), blf, asc, or several, e.g. log,mf4; made from the candump journal when the recorder "
              "stops (docs/monitor.md)"),
    _opt("rotate", metavar="SIZE|DURATION",
         help="one trace file per part, e.g. 50MB or 10min: trace_0001.log, trace_0002.log, ..."),
    _opt("monitor", nargs="?", const=f"127.0.0.1:{DEFAULT_MONITOR_PORT}", metavar="[HOST:]PORT",
         help=f"a live page of the bus beside the run (tcu-hil monitor) at http://HOST:PORT/ (default "
              f"127.0.0.1:{DEFAULT_MONITOR_PORT}; port 0: any free one); the URL is printed"),
    _opt("monitor_uds", action="store_true",
         help="let the monitor's page read the DTCs (UDS 0x19) when you click: the only frames it sends"),
)


@dataclass(frozen=True)
class RunConfig:
    scenario: str = "nominal"
    controller: str = "ofb-int"
    mode: str = "lockstep"
    calibration: Path | None = None
    out: Path = Path("runs/hil")
    max_duration: float | None = None  # s; None: 12, or the cycle's length
    after_shift: float = 0.6  # s
    no_plots: bool = False
    plots: str = "first"
    no_netns: bool = False
    no_rt: bool = False
    fault: tuple[str, ...] = ()
    fault_seed: int = 0
    kill: tuple[str, ...] = ()
    restart: tuple[str, ...] = ()
    after_kill: float = 0.5  # s
    diag: Path | None = None
    nvm: Path | None = None
    xcp: Path | None = None
    driver: bool = False
    cycle: str | None = None  # a shipped cycle's name or a CSV file
    shift_schedule: Path | None = None
    secoc_key: Path | None = None
    trace_format: str = "log"
    rotate: str | None = None
    monitor: str | None = None  # [HOST:]PORT
    monitor_uds: bool = False
    bus_profile: str = DEFAULT_PROFILE
    bus: dict = field(default_factory=dict)  # BUS_KEYS given on the command line
    inside_netns: bool = False
    debug: bool = False

    @classmethod
    def from_args(cls, args) -> "RunConfig":
        """From a Namespace of add_run_arguments() (extra attributes are ignored)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"bus"}
        values = {n: getattr(args, n) for n in names if hasattr(args, n)}
        for n in ("fault", "kill", "restart"):
            values[n] = tuple(values.get(n) or ())
        bus = {k: getattr(args, k) for k in BUS_KEYS if getattr(args, k, None) is not None}
        if bus.get("udp_hop_limit") == 0:
            del bus["udp_hop_limit"]  # the default
        return cls(**values, bus=bus)

    def replace(self, **changes) -> "RunConfig":
        return dataclasses.replace(self, **changes)

    # --- what the options mean, parsed once (one-line ValueErrors) -------------------------
    @cached_property
    def fault_specs(self) -> list:
        from hil_scripts.faults.grammar import parse_fault
        return [parse_fault(t, self.mode, self.bus_profile) for t in self.fault]

    @cached_property
    def kill_specs(self) -> list:
        from hil_scripts.faults.grammar import check_kills, parse_kill
        specs = [parse_kill(t, "kill") for t in self.kill] + [parse_kill(t, "restart") for t in self.restart]
        check_kills(specs, self.mode)
        return specs

    @cached_property
    def drive_cycle(self):
        """The drive cycle (plant_emulator.cycle.DriveCycle), None without --cycle."""
        from plant_emulator.cycle import load_cycle
        return load_cycle(self.cycle) if self.cycle is not None else None

    @property
    def duration_s(self) -> float:
        """How long the TCU runs: --max-duration, else the cycle's length, else 12 s."""
        if self.max_duration is not None:
            return self.max_duration
        return self.drive_cycle.duration_s if self.drive_cycle is not None else 12.0

    @property
    def with_driver(self) -> bool:
        """The bus has DRIVER_Demand and the TCU takes its pedal from it (--driver, --cycle)."""
        return self.driver or self.cycle is not None

    def cycle_argv(self) -> list[str]:
        """--cycle for a node: a file as an absolute path (the node may run elsewhere), a name as is."""
        if self.cycle is None:
            return []
        return ["--cycle", str(Path(self.cycle).resolve()) if Path(self.cycle).is_file() else self.cycle]

    @cached_property
    def trace_formats(self) -> tuple[str, ...]:
        from hil_scripts.nodes.recorder import parse_formats
        return _one_line(parse_formats, self.trace_format, "--trace-format")

    def validate(self) -> None:
        """Everything the nodes would refuse, refused here in one line before any starts."""
        from plant_emulator import load_scenario
        from tcu.calibration import load_calibration
        from tcu.phases import ControllerKind
        load_scenario(self.scenario)
        from tcu.shift_schedule import load_shift_schedule
        load_shift_schedule(self.shift_schedule, load_calibration(self.calibration))
        ControllerKind.parse(self.controller)
        if self.max_duration is not None and not self.max_duration > 0:
            raise ValueError(f"--max-duration: expected > 0 s, got {self.max_duration}")
        self.drive_cycle  # noqa: B018  (a bad cycle file: one clear error before any node starts)
        self.fault_specs, self.kill_specs, self.trace_formats  # noqa: B018  (parse now: one clear error)
        if self.rotate is not None:
            from hil_scripts.nodes.recorder import parse_rotate
            _one_line(parse_rotate, self.rotate, "--rotate")
        if self.monitor is not None:
            from hil_scripts.monitor.server import parse_address
            parse_address(self.monitor)
        if self.diag is not None:
            from hil_scripts.uds.commands import parse_script
            try:
                text = Path(self.diag).read_text(encoding="utf-8")
            except OSError as exc:
                raise ValueError(f"--diag {self.diag}: cannot read: {exc.strerror or exc}") from None
            parse_script(text, str(self.diag))
        from hil_scripts.xcp.run_hook import check
        check(self)

    # --- the bus options as node arguments --------------------------------------------------
    def bus_argv(self) -> list[str]:
        return [x for k in BUS_KEYS if k in self.bus for x in ("--" + k.replace("_", "-"), str(self.bus[k]))]

    def self_argv(self) -> list[str]:
        """This run's own command line, for the launcher's re-exec in a network namespace
        (without python-can's MF4 support when no MF4 trace is asked for: launch.without_mf4)."""
        start = ["-m", "hil_scripts.cli"] if "mf4" in self.trace_formats else \
            ["-m", "hil_scripts.launch.without_mf4", "hil_scripts.cli"]
        argv = [sys.executable, *start] + (["--debug"] if self.debug else []) + ["run"]
        for o in OPTIONS:
            v = getattr(self, o.name)
            if o.kwargs.get("action") == "store_true":
                argv += [o.flag] if v else []
            elif o.kwargs.get("action") == "append":
                argv += [x for item in v for x in (o.flag, item)]
            elif o.name == "cycle":
                argv += self.cycle_argv()
            elif v is not None:
                argv += [o.flag, str(Path(v).resolve()) if o.path else str(v)]
        return argv + ["--bus-profile", self.bus_profile, "--inside-netns"] + self.bus_argv()


def _one_line(parse, text, flag):
    import argparse
    try:
        return parse(text)
    except argparse.ArgumentTypeError as exc:
        raise ValueError(str(exc) if str(exc).startswith("--") else f"{flag}: {exc}") from None


def add_run_arguments(p, *, hide_netns: bool = True) -> None:
    """The options of `tcu-hil run` (OPTIONS, the bus profile and the bus)."""
    import argparse
    for o in OPTIONS:
        p.add_argument(o.flag, dest=o.name, **o.kwargs)
    add_profile_argument(p, extra_help="; see tcu-hil busload")
    p.add_argument("--inside-netns", action="store_true", help=argparse.SUPPRESS if hide_netns else None)
    add_bus_arguments(p)
