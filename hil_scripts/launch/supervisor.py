"""The run's processes: start the recorder, the fault injector and tester (if any), the plant
and the TCU together, wait until each has its bus open, power the TCU on, watch them (planned
kills and restarts, unplanned deaths), stop them in order, then write the run's results.

Nothing is sent before the TCU powers on: the plant waits for its first command, the
injector for SimTime, and the TCU for the go file, created once every other node listens.
The launcher's own files (ready, go and pid files, restart markers, a run's SecOC key) live
in a private temporary folder, removed at the end; the user's folder gets the outputs and
the nodes' records under nodes/.

The nodes run in their own process group, so a Ctrl-C in the terminal reaches the launcher
alone, which then stops them in order (the recorder last, so the trace holds the end) and
writes the results for what ran. A recorder or monitor that dies does not end the run: the
recorder's journal is converted here then (docs/monitor.md).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dbc.bus import open_bus
from dbc.profiles import get_profile
from dbc.secoc import load_key, new_key, write_key

from hil_scripts.launch.bus_choice import BusChoice
from hil_scripts.launch.config import RunConfig
from hil_scripts.launch.summary import write_results
from hil_scripts.nodes.recorder import finish_journal
from hil_scripts.results.cycle import cycle_exit_code
from hil_scripts.xcp import run_hook as xcp_run

# The listening socket of `--monitor`, bound by the outermost launcher (on the host's
# loopback, before a private network namespace) and inherited by the monitor node.
MONITOR_FD_ENV = "TCU_HIL_MONITOR_FD"
# A recorder converts its journal into the other formats at its stop: time for that
RECORDER_STOP_S = 600.0


# How long a node may take to open its bus and say so. Python under software emulation
# (the QEMU/vcan0 guest) starts 30-60x slower than on the host: the guest raises this.
def ready_timeout_s() -> float:
    text = os.environ.get("TCU_HIL_READY_TIMEOUT", "30")
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"TCU_HIL_READY_TIMEOUT: expected seconds, got {text!r}") from None


class ProcessFailed(ChildProcessError):
    """A child process failed: one line naming it (exit code non-zero)."""


# What a run writes into the user's folder; the nodes' own records go to NODES_DIR under it.
OUTPUTS = ("trace.log", "summary.json", "shift.png")
TRACE_GLOBS = ("trace.*", "trace_[0-9][0-9][0-9][0-9].*")  # the trace in each format, and its parts
NODES_DIR = "nodes"
# Files an older version left in the output folder (cleared at start, never written now).
_LEGACY = ("tcu.npz", "plant.npz", "tcu.json", "plant.json", "recorder.json", "injector.json", "tcu.log",
           "plant.log", "recorder.log", "injector.log", "tcu.restart.log", "plant.restart.log", "tcu.pid",
           "plant.pid", "recorder.pid", "injector.pid", ".go", "restart-tcu", "restart-plant")


def clear_outputs(out: Path) -> None:
    """Remove what an earlier run left (its outputs, its nodes' records), so nothing stale
    survives a run that fails or is killed half way."""
    for name in OUTPUTS + _LEGACY:
        (out / name).unlink(missing_ok=True)
    for pattern in TRACE_GLOBS:
        for path in out.glob(pattern):
            path.unlink()
    shutil.rmtree(out / NODES_DIR, ignore_errors=True)


class HilRun:
    def __init__(self, cfg: RunConfig, bus: BusChoice) -> None:
        self.cfg, self.bus = cfg, bus
        self.bus_argv, self.bus_desc = bus.argv, bus.description
        self.secoc_key: bytes | None = None  # the run's SecOC key, if its profile has SecOC
        self.out = Path(cfg.out)
        self.nodes = self.out / NODES_DIR
        self.work: Path | None = None  # ready/go/pid/restart files: a private temporary folder
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, object] = {}
        self.log_names: dict[str, str] = {}
        self.argvs: dict[str, tuple[str, list[str]]] = {}
        self.kills: dict = {}
        self.restarts: dict = {}
        self.killed: set[str] = set()
        self.restarted: set[str] = set()
        self.end_at: float | None = None
        self.lost: dict[str, int] = {}  # recorder/monitor that died during the run: exit code

    def _spawn(self, name: str, module: str, argv: list[str], log_name: str | None = None,
               pass_fds: tuple[int, ...] = (), mf4: bool = False) -> subprocess.Popen:
        """Start a node in its own process group (module doc); _wait_ready() then waits
        until its bus is open. A node that neither reads nor writes MF4 (``mf4`` False)
        starts without python-can's MF4 support, half a second sooner (launch.without_mf4)."""
        ready = self.work / f"{name}.ready"
        ready.unlink(missing_ok=True)
        log_name = log_name or name
        old = self.logs.get(name)
        if old is not None:
            old.close()
        log = open(self.nodes / f"{log_name}.log", "w")
        self.logs[name] = log
        self.log_names[name] = log_name
        self.argvs[name] = (module, argv)
        start = [sys.executable, "-m", module] if mf4 else [sys.executable, "-m", "hil_scripts.launch.without_mf4", module]
        p = subprocess.Popen([*start, *argv, "--ready-file", str(ready), *self.bus_argv],
                             stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, process_group=0,
                             pass_fds=pass_fds)
        self.procs[name] = p
        (self.work / f"{name}.pid").write_text(f"{p.pid}\n")
        return p

    def _wait_ready(self, name: str) -> None:
        p, ready = self.procs[name], self.work / f"{name}.ready"
        ready_s = ready_timeout_s()
        t_end = time.monotonic() + ready_s
        while not ready.exists():
            if p.poll() is not None:
                raise ProcessFailed(f"{name} exited with code {p.returncode} at start: {self._tail(name)}")
            if time.monotonic() > t_end:
                raise ProcessFailed(f"{name} not ready within {ready_s:g} s (TCU_HIL_READY_TIMEOUT)")
            time.sleep(0.01)
        ready.unlink(missing_ok=True)

    def _tail(self, name: str) -> str:
        try:
            lines = (self.nodes / f"{self.log_names.get(name, name)}.log").read_text().strip().splitlines()
        except OSError:
            return "(no log)"
        errs = [ln for ln in lines if "error" in ln.lower()]
        return (errs or lines or ["(empty log)"])[-1]

    def _stop(self, name: str, grace_s: float = 5.0) -> int | None:
        p = self.procs.get(name)
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.returncode

    def _expected_dead(self, name: str) -> bool:
        """A node killed as planned (--kill) that has not been restarted (yet or at all)."""
        return name in self.killed and name not in self.restarted

    def _watch(self, name: str) -> None:
        """Notice a planned kill of `name`; raise ProcessFailed for any other death."""
        p = self.procs.get(name)
        if p is None or p.poll() is None or self._expected_dead(name):
            return
        if p.returncode == -signal.SIGKILL and name in self.kills and name not in self.killed:
            self.killed.add(name)
            print(f"tcu-hil run: {name} killed as planned ({self.kills[name].text})", flush=True)
            if name == "tcu" and name not in self.restarts:
                self.end_at = time.monotonic() + max(self.cfg.after_kill, 0.0)
            return
        if name in ("tcu", "tester", xcp_run.PROCESS) and p.returncode == 0:
            return  # the normal end of the run; a tester whose script is done
        if name in ("recorder", "monitor"):  # passive: the run goes on without it
            if name not in self.lost:
                self.lost[name] = p.returncode
                print(f"tcu-hil run: {name} died (exit code {p.returncode}); the run goes on"
                      + (", the trace is kept as far as it was written" if name == "recorder" else ""), flush=True)
            return
        raise ProcessFailed(f"{name} exited early with code {p.returncode}: {self._tail(name)}")

    def _node(self, name: str, module: str, argv: list[str], fault_argv: list[str]) -> tuple[str, list[str]]:
        """A node's module and arguments; with wire faults, the launcher's wrapper around it
        (hil_scripts.nodes.with_faults hands the fault-injecting bus into the node)."""
        if not fault_argv:
            return module, argv
        return "hil_scripts.nodes.with_faults", [*fault_argv, "--", {"tcu": "tcu", "plant": "plant-emulator"}[name], *argv]

    def execute(self) -> int:
        out, nodes = self.out, self.nodes
        out.mkdir(parents=True, exist_ok=True)
        clear_outputs(out)
        nodes.mkdir()
        # Check the bus once here: one clear error line instead of three failing children.
        bus, _ = open_bus(self.bus.options(), profile=self.cfg.bus_profile)
        bus.shutdown()
        self.work = Path(tempfile.mkdtemp(prefix="tcu-hil-run-"))
        try:
            return self._execute()
        finally:
            shutil.rmtree(self.work, ignore_errors=True)

    def secoc_key_argv(self) -> list[str]:
        """--secoc-key for the nodes: the user's key file, or a random key made for this run in
        the run's private working directory (mode 0600; never in the output folder)."""
        prof = get_profile(self.cfg.bus_profile)
        if not prof.secured:
            if self.cfg.secoc_key:
                raise ValueError(f"--secoc-key: bus profile {prof.name} has no SecOC, expected no key")
            return []
        if self.cfg.secoc_key:
            self.secoc_key = load_key(self.cfg.secoc_key)  # one clear error here, not in each node
            return ["--secoc-key", str(Path(self.cfg.secoc_key).resolve())]
        self.secoc_key = new_key()  # for the trace check in the summary; never written out
        return ["--secoc-key", str(write_key(self.work / "secoc.key", self.secoc_key))]

    def _execute(self) -> int:
        a, out, nodes, work = self.cfg, self.out, self.nodes, self.work
        lock = a.mode == "lockstep"
        rt = ["--no-rt"] if a.no_rt else []
        specs = a.fault_specs
        kill_specs = a.kill_specs
        self.kills = {k.node: k for k in kill_specs if k.action == "kill"}
        self.restarts = {k.node: k for k in kill_specs if k.action == "restart"}
        fault_argv = [x for sp in specs if sp.sender in ("TCU", "PLANT") for x in ("--fault", sp.text)]
        prof = ["--bus-profile", a.bus_profile]
        if fault_argv:
            fault_argv += ["--fault-seed", str(a.fault_seed), *prof]
        key = self.secoc_key_argv()
        t_wall = time.monotonic()
        interrupted = False

        def _on_term(_signum, _frame):
            raise KeyboardInterrupt  # SIGTERM: the same clean stop as Ctrl-C
        signal.signal(signal.SIGTERM, _on_term)
        rcs: dict[str, int | None] = {}
        # a node's wait for its peer's first frame may last as long as the peer's start-up
        start_timeout = ["--start-timeout", str(max(30.0, ready_timeout_s()))]
        try:
            # All nodes start together (their Python start-up is most of a short run's wall
            # time, and under TCG minutes). Nothing is sent before the TCU powers on: the plant
            # waits for its first command, the injector for SimTime, and the TCU for the go
            # file, created once every other node listens.
            # The recorder runs at normal priority: it needs throughput, not latency (its 32 MB
            # socket buffer holds the frames while it waits). At SCHED_FIFO 50 it took ~30 % of
            # the plant's CPU, starved the tester (RR 40) there for seconds, and pushed the
            # CPU into the kernel's RT throttling, which pauses the plant too.
            self._spawn("recorder", "hil_scripts.nodes.recorder",
                        ["--out", str(out / "trace.log"), "--counts", str(nodes / "recorder.json"),
                         "--timestamps", "virtual" if lock else "wall", "--batch-s", "0.002", *prof,
                         "--trace-format", ",".join(a.trace_formats), *(["--rotate", a.rotate] if a.rotate else []),
                         *([] if lock or a.no_rt else ["--beside-realtime"])],
                        mf4="mf4" in a.trace_formats)
            if a.monitor is not None:
                fd = int(os.environ[MONITOR_FD_ENV])
                # it follows the recorder's journal: a socket of its own on the bus would cost
                # every sender a copy of each frame (hil_scripts.monitor.follow)
                self._spawn("monitor", "hil_scripts.cli", [
                    "monitor", "--listen-fd", str(fd), "--stats", str(nodes / "monitor.json"), *prof, *key,
                    "--follow", str(out / "trace.log"),
                    *(["--allow-uds"] if a.monitor_uds else []),
                    *([] if lock or a.no_rt else ["--beside-realtime"])], pass_fds=(fd,))
            node_specs = [sp for sp in specs if sp.sender == "INJECTOR"]
            if node_specs or kill_specs:
                self._spawn("injector", "hil_scripts.nodes.injector",
                            [*(x for sp in node_specs for x in ("--fault", sp.text)), "--seed", str(a.fault_seed),
                             *(x for k in kill_specs for x in (f"--{k.action}", k.text)),
                             "--pid-dir", str(work), "--restart-dir", str(work),
                             "--events", str(nodes / "injector.json"), *prof,
                             *([] if lock or a.no_rt else ["--rt"])])
            if a.diag is not None:
                self._spawn("tester", "hil_scripts.nodes.tester",
                            [str(Path(a.diag).resolve()), "--out", str(nodes / "diag.jsonl"), *start_timeout,
                             *([] if lock or a.no_rt else ["--rt"])])
            if a.xcp is not None:
                self._spawn(xcp_run.PROCESS, *xcp_run.spawn(a, nodes, start_timeout, prof), mf4=True)  # DAQ into MF4
            plant_max_s = plant_max_duration_s(a.duration_s, self.restarts.get("tcu"))
            self._spawn("plant", *self._node("plant", "plant_emulator.runner", [
                "--scenario", str(a.scenario), "--mode", a.mode, "--log", str(nodes / "plant.npz"),
                "--stats", str(nodes / "plant.json"), "--max-duration", str(plant_max_s), *rt, *start_timeout,
                *prof, *key, *(["--secoc-epoch-file", str(work / "plant.epoch")] if key else []),
                *(["--driver"] if a.with_driver else []), *a.cycle_argv()],
                fault_argv))
            cal = ["--calibration", str(a.calibration)] if a.calibration else []
            cal += ["--shift-schedule", str(Path(a.shift_schedule).resolve())] if a.shift_schedule else []
            cal += ["--driver"] if a.with_driver else []
            go = work / "go"
            self._spawn("tcu", *self._node("tcu", "tcu.runner", [
                "--controller", a.controller, "--mode", a.mode, "--log", str(nodes / "tcu.npz"),
                "--stats", str(nodes / "tcu.json"), "--max-duration", str(a.duration_s),
                # a cycle runs to its end, every shift included
                "--after-shift", str(-1.0 if a.cycle is not None else a.after_shift), "--go-file", str(go), *start_timeout, *cal, *rt, *prof, *key,
                "--nvm", str(Path(a.nvm) if a.nvm else out / "dtc_memory.json")], fault_argv))
            for name in list(self.procs):
                self._wait_ready(name)
            go.touch()
            # A last resort (a stalled lockstep run ends in the nodes' --lockstep-timeout),
            # counted from the go: the start-up has its own bound (TCU_HIL_READY_TIMEOUT), and
            # under TCG took 7 of the 9 minutes this allowed a run with an XCP master, which
            # then stopped a run that was stepping. Lockstep there steps at ~1/100 of real time
            # (9-10 steps/s with the master's DAQ list, the host loaded).
            t_go = time.monotonic()
            limit = run_wall_limit_s(plant_max_s, lock)
            while True:
                for node in list(self.restarts):
                    if node in self.killed and node not in self.restarted and (work / f"restart-{node}").exists():
                        module, argv = self.argvs[node]
                        self.restarted.add(node)
                        self._spawn(node, module, argv, log_name=f"{node}.restart")
                        self._wait_ready(node)
                        print(f"tcu-hil run: {node} restarted as planned ({self.restarts[node].text})", flush=True)
                for name in ("tcu", "plant", "recorder", "injector", "tester", xcp_run.PROCESS, "monitor"):
                    self._watch(name)
                if self.procs["tcu"].poll() == 0:
                    break
                if self.end_at is not None and time.monotonic() > self.end_at:
                    break
                if time.monotonic() - t_go > limit:
                    raise ProcessFailed(f"run did not finish within {limit:.0f} s wall time of its start")
                time.sleep(0.02)
            # The TCU has exited, so its frames are in the kernel's queues; loopback delivery
            # (a softirq, most often inside the send) may lag by microseconds, not more.
            time.sleep(0.05)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # finish the clean-up even on a second Ctrl-C
            try:
                for name in ("tester", xcp_run.PROCESS, "injector", "tcu", "plant", "monitor"):
                    rcs[name] = None if self._expected_dead(name) else self._stop(name)
                time.sleep(0.05)  # the senders have exited: what they sent is queued (as above)
                rcs["recorder"] = self._stop("recorder", RECORDER_STOP_S)
                for name in self.lost:
                    rcs[name] = None  # said when it died
                if rcs["recorder"] not in (0, None) or "recorder" in self.lost:
                    finish_journal(out / "trace.log", a.trace_formats, get_profile(a.bus_profile).dbc_path)
            finally:
                for log in self.logs.values():
                    log.close()
                signal.signal(signal.SIGINT, signal.default_int_handler)
        wall = time.monotonic() - t_wall
        failed = {n: rc for n, rc in rcs.items() if rc not in (0, None)}
        if failed and not interrupted:
            n, rc = next(iter(failed.items()))
            raise ProcessFailed(f"{n} failed with exit code {rc}: {self._tail(n)}")
        summary = write_results(out, a, self.bus_desc, wall, killed=sorted(self.killed),
                                restarted=sorted(self.restarted), secoc_key=self.secoc_key)
        if interrupted:
            print("tcu-hil run: interrupted; processes stopped, trace and results written for what ran",
                  file=sys.stderr)
            return 130
        # 0: the shift completed (a fault run too: through the faults, or through the abort
        # ramp that finishes it); 1: it did not (aborted back to 1st, a node killed, timed out).
        # A cycle: 0 when it ran to its end and every shift it started completed.
        cy = summary.get("cycle")
        if a.cycle is not None:
            return cycle_exit_code(cy)
        return 0 if summary["shift_completed"] else 1


def run_wall_limit_s(plant_max_s: float, lockstep: bool) -> float:
    """Wall time a run may take from the go before the launcher gives up on it."""
    return plant_max_s * (100.0 if lockstep else 2.0) + 30.0


def plant_max_duration_s(tcu_max_s: float, tcu_restart=None) -> float:
    """The plant's end is a safety net (the launcher stops it): it must outlast the TCU, and a
    restarted TCU runs its --max-duration again from its own, possibly slow, start."""
    extra = tcu_restart.at_s + ready_timeout_s() if tcu_restart is not None else 0.0
    return tcu_max_s + 5.0 + extra
