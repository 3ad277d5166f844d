"""`tcu-hil sweep` on a tiny N: schema, files, re-runnable case files, verdict rules.
(The N = 1000 timing is a benchmark, not a test: see BENCHMARKS.md.)"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil_scripts.envelope.cases import CHUNK_CASES, ENVELOPE, draw_cases, draw_chunk
from hil_scripts.envelope.verdict import verdict
from plant_emulator import load_scenario
from tcu.calibration import load_calibration


def test_cases_cover_the_envelope_and_are_seeded():
    a, b = draw_cases(50, 3), draw_cases(50, 3)
    assert a == b and draw_cases(50, 4) != a
    for key, (lo, hi) in ENVELOPE.items():
        vals = [c[key] for c in a]
        assert lo <= min(vals) and max(vals) <= hi
        assert max(vals) - min(vals) > 0.5 * (hi - lo)  # spread over the range


def test_a_case_depends_only_on_the_seed_and_its_index():
    """Each chunk draws from its own SeedSequence child: the first cases of a longer sweep are
    the cases of a shorter one, and a chunk drawn alone equals its slice of the sweep."""
    long = draw_cases(3 * CHUNK_CASES + 7, 5)
    assert draw_cases(CHUNK_CASES + 3, 5) == long[:CHUNK_CASES + 3]
    assert draw_chunk(5, 2, CHUNK_CASES) == long[2 * CHUNK_CASES:3 * CHUNK_CASES]
    assert draw_chunk(5, 1, 10) != draw_chunk(5, 2, 10)  # chunks do not repeat each other


def test_verdict_rules():
    ok = {"shift_completed": True, "inertia_phase_s": 0.40, "max_abs_slip_error_rad_s": 9.0, "lockup_jerk_max_m_s3": 20.0}
    assert verdict(ok) == []
    assert verdict({**ok, "shift_completed": False}) == ["shift not completed"]
    assert "inertia phase" in verdict({**ok, "inertia_phase_s": 0.46})[0]
    assert "max slip error" in verdict({**ok, "max_abs_slip_error_rad_s": 15.5})[0]
    assert "jerk" in verdict({**ok, "lockup_jerk_max_m_s3": 1e3})[0]


def test_verdict_rules_of_the_other_shift_types():
    from hil_scripts.envelope.shift_types import SHIFTS
    ok = {"shift_completed": True, "inertia_phase_s": 0.55, "max_abs_slip_error_rad_s": 9.0, "lockup_jerk_max_m_s3": 20.0}
    off = SHIFTS["power_off_up"].criteria
    assert verdict(ok, off) == [] and "inertia phase" in verdict(ok)[0]  # 0.55 s: the power-on window is 0.35-0.45
    assert "max slip error" in verdict({**ok, "max_abs_slip_error_rad_s": 10.5}, off)[0]  # 10 rad/s, not 15
    assert verdict({**ok, "max_abs_slip_error_rad_s": 10.5, "inertia_phase_s": 0.4}) == []


@pytest.mark.parametrize("shift, gears", [("power_off_up", (1, 2)), ("coast_down", (2, 1)), ("power_on_down", (2, 1))])
def test_each_shift_types_driver_script_brings_its_shift(shift, gears):
    """The sweep's script for each type (hil_scripts.envelope.shift_types) gives that shift in
    the three scenarios, a light car and a heavy one on a slope alike (speed triggers, not
    times), and the record the sweep judges is that shift's: its gears, its inertia phase
    within the type's window."""
    from hil_scripts.envelope.shift_types import SHIFTS, options_for
    from hil_scripts.envelope.sweep import SWEEP_OPTIONS
    from hil_scripts.sim.batch import simulate_batch
    sh = SHIFTS[shift]
    res = simulate_batch([load_scenario(s) for s in ("nominal", "heavy", "light")], load_calibration(), ["ofb-int"],
                         options_for(sh, SWEEP_OPTIONS), jobs=1)
    lo, hi = sh.criteria.inertia_window_s
    for s in res.summaries:
        assert s["shift_completed"] and (s["from_gear"], s["to_gear"]) == gears, s
        assert lo <= s["inertia_phase_s"] <= hi, s


def test_sweep_of_a_shift_type_is_its_own_sweep(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "sweep", "--n", "2", "--seed", "170",
                           "--shift", "coast_down", "--no-progress", "--out", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode in (0, 1), proc.stderr
    rep = json.loads((tmp_path / "sweep.json").read_text())
    assert rep["shift"] == "coast_down" and rep["limits"]["max_abs_slip_error_rad_s"] == 10.0
    assert "of the coast_down shift" in proc.stdout and "coast_down" in (tmp_path / "sweep.md").read_text()
    other = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "sweep", "--resume", str(tmp_path),
                            "--shift", "power_on_up"], capture_output=True, text=True)
    assert other.returncode == 2 and "--shift power_on_up" in other.stderr and "coast_down" in other.stderr
    bad = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "sweep", "--shift", "sideways", "--n", "1",
                          "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert bad.returncode == 2 and "power_off_up" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_sweep_command_writes_report_and_rerunnable_cases(tmp_path):
    # seed 170: two light cases (1194 kg and 1151 kg, downhill) that shift early; any seed
    # exercises the same code, the launch of a heavy case only costs simulated seconds
    proc = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "sweep", "--n", "2", "--seed", "170",
                           "--out", str(tmp_path)], capture_output=True, text=True)
    assert "shifts/s" in proc.stdout
    assert "Dask scheduler tcp://127.0.0.1:" in proc.stdout and "dashboard http://127.0.0.1:" in proc.stdout
    assert "2/2" in proc.stderr and "case/s" in proc.stderr  # the progress bar: cases done, rate
    rep = json.loads((tmp_path / "sweep.json").read_text())
    # the exit code says whether every case of the gate controller (ofb-int) passed
    assert proc.returncode == (1 if rep["controllers"]["ofb-int"]["failing_cases"] else 0), proc.stderr
    gate = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "sweep", "--n", "2", "--seed", "170", "--gate", "sf",
                           "--out", str(tmp_path / "sf")], capture_output=True, text=True)
    assert gate.returncode == (1 if rep["controllers"]["sf"]["failing_cases"] else 0)
    assert set(rep["controllers"]) == {"sf", "ofb", "ofb-int"} and rep["n"] == 2
    for c in rep["controllers"].values():
        assert 0.0 <= c["pass_rate"] <= 1.0
        assert c["max_error_p50_rad_s"] <= c["max_error_p95_rad_s"] <= c["max_error_max_rad_s"]
        for w in c["worst"]:
            params = load_scenario(w["scenario_file"])  # a case re-runs alone as a scenario file
            for key, v in w["parameters"].items():
                assert params.get(key) == v
    assert "| ofb-int |" in (tmp_path / "sweep.md").read_text()
    assert (tmp_path / "sweep_hist.png").stat().st_size > 5000 and (tmp_path / "sweep_params.png").exists()


def test_results_do_not_depend_on_threads_or_chunks():
    """Cases run in parallel threads, in chunks of the driver; each case is independent, so
    the summaries are the same with one thread, two, and one case per call, in draw order
    (1.2 s simulated keeps it short: fill and torque phase)."""
    from hil_scripts.sim import batch
    from hil_scripts.sim.closed_loop import SimOptions
    from tcu.calibration import load_calibration

    base = load_scenario("nominal")
    params = [batch.with_overrides(base, c, name=f"c{i}") for i, c in enumerate(draw_cases(3, 7))]
    cal, opts = load_calibration(), SimOptions(max_duration_s=1.2)
    one = batch.simulate_batch(params, cal, ["ofb", "ofb-int"], opts, jobs=1)
    two = batch.simulate_batch(params, cal, ["ofb", "ofb-int"], opts, jobs=2)
    chunk, batch.CHUNK_CASES = batch.CHUNK_CASES, 1
    try:
        single = batch.simulate_batch(params, cal, ["ofb", "ofb-int"], opts, jobs=2)
    finally:
        batch.CHUNK_CASES = chunk
    assert [s["scenario"] for s in two.summaries] == [f"c{i}" for i in (0, 1, 2)] * 2
    for other in (two, single):
        assert json.dumps(other.summaries, sort_keys=True) == json.dumps(one.summaries, sort_keys=True)


def test_pass_rate_on_a_seed_the_gains_were_not_tuned_on(tmp_path):
    """The envelope pass rate itself, on 200 cases of seed 11 (the shipped gains were chosen on
    seed 1): ofb-int passes at least 98 % (none of 200 fails today; 3 did with the calibration
    before the dead-time prediction), and beats ofb and sf."""
    from hil_scripts.envelope.sweep import run_sweep
    from tcu.calibration import load_calibration
    rep = run_sweep(load_scenario("nominal"), load_calibration(), 200, 11, tmp_path)
    rates = {ctl: c["pass_rate"] for ctl, c in rep["controllers"].items()}
    assert rates["ofb-int"] >= 0.98, rep["controllers"]["ofb-int"]["failing_cases"]
    assert rates["ofb-int"] > rates["ofb"] > rates["sf"]
