"""Which bus a run's processes use, and the private network namespace around them.

--interface/--channel (or python-can's own configuration) are used as named. Otherwise
socketcan vcan0 if it exists, else udp_multicast (hop_limit 0) on a group and port chosen for
this run and, when this process may create one (root, `unshare -n`), every process of the run
in one private network namespace, so nothing leaves the host.
"""
from __future__ import annotations

import os
import signal
import subprocess
from dataclasses import dataclass

from dbc.bus import UDP, VCAN0, _python_can_config, choose_udp_group, udp_env
from dbc.netns import netns_command, netns_unavailable_reason

_INT_KEYS = ("bitrate", "udp_hop_limit", "udp_port", "f_clock")


@dataclass(frozen=True)
class BusChoice:
    description: str  # for the user, e.g. "udp_multicast group ... (default: no vcan0)"
    env: dict[str, str]  # for the children (the udp_multicast group and port)
    argv: list[str]  # bus options for every node
    wants_netns: bool  # a udp_multicast default: the run belongs in a private namespace

    def options(self) -> dict:
        """The node bus options as dbc.bus.open_bus takes them."""
        opts, it = {}, iter(self.argv)
        for key in it:
            k, val = key[2:].replace("-", "_"), next(it)
            opts[k] = int(val) if k in _INT_KEYS else val
        return opts


def choose_bus(bus: dict, *, inside_netns: bool = False, hop_limit: int = 0) -> BusChoice:
    """``bus``: the bus options given on the command line (RunConfig.bus)."""
    argv = [x for k, v in bus.items() for x in ("--" + k.replace("_", "-"), str(v))]
    if bus.get("interface") or bus.get("channel"):
        return BusChoice("bus as named on the command line", {}, argv, False)
    if _python_can_config() is not None:
        return BusChoice("bus from python-can's configuration", {}, argv, False)
    if VCAN0.exists() and not inside_netns:
        return BusChoice("socketcan vcan0 (default: vcan0 present)", {},
                         ["--interface", "socketcan", "--channel", "vcan0"] + argv, False)
    env = {k: os.environ[k] for k in ("CAN_HIL_UDP_GROUP", "CAN_HIL_UDP_PORT") if os.environ.get(k)}
    if not env:
        env = udp_env(choose_udp_group())
    desc = (f"udp_multicast group {env.get('CAN_HIL_UDP_GROUP')} port {env.get('CAN_HIL_UDP_PORT')} "
            f"hop_limit {bus.get('udp_hop_limit', hop_limit)} (default: no vcan0)")
    return BusChoice(desc, env, ["--interface", UDP] + argv, True)


def netns_refusal() -> str | None:
    """Why this process cannot put a run into a private network namespace (None: it can)."""
    return "not root" if os.geteuid() != 0 else netns_unavailable_reason()


def run_in_netns(argv: list[str], env: dict[str, str], pass_fds: tuple[int, ...] = ()) -> int:
    """Run ``argv`` (this command again, with --inside-netns) in a private network namespace;
    its exit code (128 + N when killed by signal N). SIGTERM/SIGHUP are passed on; Ctrl-C
    reaches the child itself (same process group), which then finishes its clean-up.
    ``pass_fds``: sockets bound here (in the host's namespace) that the child inherits."""
    child = subprocess.Popen(netns_command(argv), env={**os.environ, **env}, pass_fds=pass_fds)
    forward = lambda signum, _f: child.send_signal(signum)  # noqa: E731
    old = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        while True:
            try:
                rc = child.wait()
                return 128 - rc if rc < 0 else rc
            except KeyboardInterrupt:
                continue
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if child.poll() is None:
            child.kill()
