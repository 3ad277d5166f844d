"""Start a node's module without python-can's MF4 support:
``python -m hil_scripts.launch.without_mf4 MODULE [ARGS...]``.

python-can 4.6 imports asammdf, and pandas with it, at ``import can`` whenever asammdf is
installed, for its MF4 reader and writer. That is 0.5-0.6 s of every process's start-up on
this machine, and 1-2 s when it is loaded; a run starts four to six processes, and the test
suite some hundred runs. The supervisor starts the nodes that neither read nor write MF4
through this module: it marks asammdf absent (a ``None`` in ``sys.modules`` makes its import
raise ImportError, which python-can takes as "no MF4") and runs MODULE as ``__main__``.
"""
from __future__ import annotations

import runpy
import sys


def block() -> None:
    """Make python-can see no MF4 support in this process (call before ``import can``)."""
    sys.modules.setdefault("asammdf", None)


def main() -> None:
    if len(sys.argv) < 2:
        raise SystemExit("usage: python -m hil_scripts.launch.without_mf4 MODULE [ARGS...]")
    block()
    module = sys.argv.pop(1)
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
