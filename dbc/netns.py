"""Run a command inside a private network namespace whose loopback carries IPv4 multicast.

For tests and end-to-end runs over python-can's udp_multicast: inside
``unshare -n`` only ``lo`` exists, so no frame can leave the host or reach another run.
Needs root (or user namespaces) and iproute2's ``ip``.
"""
from __future__ import annotations

import functools
import shutil
import subprocess
from typing import Sequence

# lo is down in a fresh namespace and has no multicast route; 239/8 covers choose_udp_group().
SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 239.0.0.0/8 dev lo"

__all__ = ["SETUP", "netns_command", "netns_available", "netns_unavailable_reason"]


def netns_command(argv: Sequence[str]) -> list[str]:
    """argv wrapped to run in a fresh network namespace (pass to subprocess without shell)."""
    argv = [str(a) for a in argv]
    if not argv:
        raise ValueError("netns_command: expected a command to run, got an empty argv")
    # "$@" hands argv through sh untouched: no quoting of user arguments needed.
    return ["unshare", "-n", "sh", "-c", f'{SETUP} && exec "$@"', "netns", *argv]


@functools.lru_cache(maxsize=1)
def netns_unavailable_reason() -> str | None:
    """None if netns_command() works here, else why not (one line)."""
    for tool in ("unshare", "ip", "sh"):
        if shutil.which(tool) is None:
            return f"{tool} not found on PATH"
    try:
        done = subprocess.run(netns_command(["true"]), capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare -n failed: {exc}"
    if done.returncode != 0:
        err = " ".join(done.stderr.split()) or f"exit code {done.returncode}"
        return f"unshare -n with multicast loopback failed: {err}"
    return None


def netns_available() -> bool:
    return netns_unavailable_reason() is None
