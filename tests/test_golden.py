"""Current behaviour, held exactly: the shipped calibration's figures and frames, as the
golden data in tests/data records them (tests/data/README.md). Lockstep and offline runs are
deterministic, so they are compared to 1e-9 or byte for byte.

The golden data is regenerated deliberately (hil_scripts/tools/make_golden.sh), in a commit
of its own with no code change, whose message gives the old and new figures. The frozen
reference of the paper-faithful configuration is tests/test_reference.py (never regenerated).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest

from dbc.netns import netns_command, netns_unavailable_reason
from hil_scripts.results.metrics import summarize
from hil_scripts.sim.closed_loop import simulate
from plant_emulator import load_scenario
from tcu.calibration import load_calibration

DATA = Path(__file__).resolve().parent / "data"
ROOT = DATA.parents[1]
COMPARE = json.loads((DATA / "golden_compare.json").read_text())
REGEN = "an intended behaviour change: regenerate with hil_scripts/tools/make_golden.sh, in a commit of its own"


@pytest.mark.parametrize("name", sorted(COMPARE["runs"]))
def test_nine_runs_of_the_shipped_calibration(name):
    scenario, controller = name.split("_", 1)
    s = summarize(simulate(load_scenario(scenario), load_calibration(), controller))
    s.update(s["shifts"][0])
    for key, v in COMPARE["runs"][name].items():
        if isinstance(v, bool) or v is None:
            assert s[key] == v, (key, REGEN)
        else:
            assert s[key] == pytest.approx(v, rel=0, abs=1e-9), (key, s[key], v, REGEN)


@pytest.mark.skipif(netns_unavailable_reason() is not None,
                    reason=f"needs a private network namespace: {netns_unavailable_reason()}")
def test_lockstep_run_sends_the_golden_payloads(tmp_path):
    argv = [sys.executable, "-m", "hil_scripts.cli", "run", "--mode", "lockstep", "--scenario", "nominal",
            "--controller", "ofb-int", "--after-shift", "0.3", "--out", str(tmp_path), "--no-netns", "--no-plots"]
    done = subprocess.run(netns_command(argv), cwd=ROOT, capture_output=True, text=True, timeout=150)
    assert done.returncode == 0, done.stdout + done.stderr

    golden = per_message(can.LogReader(str(DATA / "golden_lockstep.log.gz")))
    new = per_message(can.LogReader(str(tmp_path / "trace.log")))
    assert set(new) == set(golden)
    for i, payloads in golden.items():
        assert new[i] == payloads, f"0x{i:03X}: {len(new[i])} frames vs {len(payloads)} in the golden trace; {REGEN}"


def per_message(frames) -> dict[int, list[bytes]]:
    """Each CAN ID's payloads in order (python-can frames)."""
    out: dict[int, list[bytes]] = {}
    for m in frames:
        out.setdefault(m.arbitration_id, []).append(bytes(m.data))
    return out


def lockstep_figure(profile: str, scenario: str, controller: str = "ofb-int") -> float:
    """The golden max slip error of a lockstep run (tests/data/golden_lockstep_figures.json)."""
    figures = json.loads((DATA / "golden_lockstep_figures.json").read_text())["runs"]
    return figures[f"{profile}/{scenario}/{controller}"]
