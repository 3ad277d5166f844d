"""Compile the project's numba cores into their cache (or check that they load from it):

    python -m hil_scripts.sim.warm [--all]

The TCU and the plant compile before their loops start anyway (never inside a tick); this
builds the cache ahead, e.g. for a guest whose emulated CPU cannot afford to compile
(hil_scripts/tools/vcan-vm runs it with NUMBA_CPU_NAME=generic, the target the guest loads).
``--all`` adds the closed-loop driver of `tcu-hil sim` and `sweep`.

A warm that succeeded leaves a stamp beside numba's cache: a digest of the sources the cores
are built from, the Python and numba versions and the CPU numba compiles for. `tcu-hil run`
warms only when the stamp does not match (``if_stale``): loading the cores to find them
cached cost every run 1-1.5 s before its nodes could start, and the nodes load them again.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import os
import platform
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[2]
# every source a compiled core is built from, or that decides how numba caches it
_SOURCE_DIRS = ("tcu", "plant_emulator", "dbc", "hil_scripts/sim")


def warm_cores(*, driver: bool = False, if_stale: bool = False) -> float:
    """Compile (or load from the cache) the plant's and the TCU's cores, and with ``driver``
    the closed-loop driver; returns the seconds it took. ``if_stale``: only when no stamp of
    an earlier warm of the same sources, versions and CPU is there (0.0 then)."""
    t0 = time.monotonic()
    stamp, want = _stamp_path(driver), _fingerprint(driver)
    if if_stale and _read(stamp) == want:
        return 0.0
    from plant_emulator import core as plant_core
    from tcu import core as tcu_core
    plant_core.warm_up()
    tcu_core.warm_up()
    if driver:
        from hil_scripts.sim import closed_loop
        closed_loop.warm_up()
    for d in ((False, True) if driver else (False,)):
        _write(_stamp_path(d), _fingerprint(d))
    return time.monotonic() - t0


def _stamp_path(driver: bool) -> Path:
    # beside numba's cache, so that removing the cache removes the stamp with it
    base = Path(os.environ["NUMBA_CACHE_DIR"]) if os.environ.get("NUMBA_CACHE_DIR") else _ROOT / "tcu" / "__pycache__"
    return base / ("warm-cores-driver.stamp" if driver else "warm-cores.stamp")


def _fingerprint(driver: bool) -> str:
    h = hashlib.sha256()
    env = " ".join(f"{k}={os.environ.get(k, '')}" for k in ("NUMBA_CPU_NAME", "NUMBA_CPU_FEATURES", "NUMBA_OPT"))
    h.update(f"{sys.version}|numba {importlib.metadata.version('numba')}|{platform.machine()}|{env}|"
             f"driver {driver}".encode())
    h.update(_cpu_identity())
    for d in _SOURCE_DIRS:
        for f in sorted((_ROOT / d).rglob("*.py")):
            h.update(str(f.relative_to(_ROOT)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def _cpu_identity() -> bytes:
    """The host CPU's model and flags (numba compiles for them, unless NUMBA_CPU_NAME says)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor().encode()
    keep = {ln for ln in lines if ln.startswith(("model name", "flags", "vendor_id", "cpu family", "model\t"))}
    return "\n".join(sorted(keep)).encode()


def _read(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None


def _write(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    except OSError:  # a read-only install: numba does not cache there either
        pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil_scripts.sim.warm", description=__doc__.splitlines()[0])
    p.add_argument("--all", action="store_true", help="also the closed-loop driver (sim, sweep)")
    a = p.parse_args(argv)
    print(f"warm: compiled cores ready in {warm_cores(driver=a.all):.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
