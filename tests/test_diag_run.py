"""Diagnostics beside a running HIL: udsoncan's own Client, over can-isotp on the run's bus,
in a third process (`tcu-hil run --diag SCRIPT` starts hil_scripts.nodes.tester), against the
TCU process in realtime, with a fault injected on the wire; and the DTC memory across a
killed and restarted TCU. A realtime run may miss once (the machine is shared) and is tried
again; a second miss fails (tests/realtime.py)."""
from __future__ import annotations

import json

import pytest

from hil_scripts.sim.closed_loop import simulate
from hil_scripts.results.metrics import summarize
from plant_emulator import load_scenario
from tcu.calibration import load_calibration

from .realtime import host_disturbance, loop_misses, retry
from .test_hil_run import hil_run, netns_unavailable_reason

pytestmark = pytest.mark.skipif(netns_unavailable_reason() is not None,
                                reason=f"needs a private network namespace: {netns_unavailable_reason()}")

# the gain the exchange writes: one the shift shows with the shipped calibration (10 moved the
# max slip error by only 1.24 rad/s with the fifth search's gains; 5 moves it by 2.1)
KAPPA1_WRITTEN = 5.0


def exchange_script(wait_s: float) -> str:
    """The exchange of the issue: after the fault, read the DTCs, clear, read again, a write
    refused without unlock, a write, a read back (7 lines: results on lines 1-7)."""
    k = f"{KAPPA1_WRITTEN:g}"
    return (f"wait {wait_s:g}\ndtc\nclear\ndtc\nwrite --no-unlock kappa1 {k}\nwrite kappa1 {k}\n"
            "read kappa1\n")


# the run injects stop:PLANT_Speeds@0.5s+100ms: some 9 failed evaluations (10 ms apart), so
# the DTC is confirmed (3 needed) even when a VM pause costs the TCU a few ticks
SCRIPT = exchange_script(0.7)


def by_line(summary):
    return {r["line"]: r for r in summary.get("diag_script", [])}


def script_misses(s, ref_new, ref_default):
    if "_failed" in s:
        return [f"run failed (exit {s['_returncode']}): {s['_failed']}"]
    why = []
    r = by_line(s)
    if len(r) != 7:
        why.append(f"script results {len(r)} of 7: {r}")
        return why
    # every command answered as the exchange expects: line 5 (write without unlock) refused
    off = {k: x for k, x in r.items() if bool(x.get("ok")) is not (k != 5)}
    if off:
        why.append(f"commands not answered as expected: {off}")
    if s["_returncode"] != 0 or not s["shift_completed"]:
        why.append(f"shift not completed (exit {s['_returncode']})")
    err = s.get("max_abs_slip_error_rad_s")
    if err is None or abs(err - ref_new) > 0.5:
        why.append(f"max slip error {err} not within 0.5 of the new gain's {ref_new:.2f} (default {ref_default:.2f})")
    return why


@pytest.mark.realtime
def test_tester_beside_a_realtime_run_reads_clears_and_writes(request, tmp_path):
    script = tmp_path / "diag.txt"
    script.write_text(SCRIPT)
    # kappa1 5: 4.96 rad/s against 2.86 (10 gave 4.10 with the fifth search's calibration, too close)
    cal_new = load_calibration().replace(slip_controller={"kappa1_per_s": 5.0})
    ref_new = summarize(simulate(load_scenario("nominal"), cal_new, "ofb-int"))["max_abs_slip_error_rad_s"]
    ref_default = summarize(simulate(load_scenario("nominal"), load_calibration(), "ofb-int"))[
        "max_abs_slip_error_rad_s"]
    assert ref_new - ref_default > 1.5  # the new gain is one the shift shows

    def attempt(i):
        out = tmp_path / f"try{i}"
        s = hil_run(out, mode="realtime", extra=("--fault", "stop:PLANT_Speeds@0.5s+100ms", "--diag", str(script)),
                    check=False)
        return (s, out), script_misses(s, ref_new, ref_default) + loop_misses(s)
    s, out = retry(request, attempt)
    r = by_line(s)
    dtcs = {d["code"]: d for d in r[2]["dtcs"]}
    p0717 = dtcs["P0717"]
    assert "testFailedSinceLastClear" in p0717["status_bits"] and "confirmedDTC" in p0717["status_bits"]
    assert 0.50 <= p0717["snapshot"]["sim_time"] <= 0.52 and p0717["snapshot"]["shift_phase"] == "fault"
    assert r[3]["ok"] and r[4]["dtcs"] == []
    assert not r[5]["ok"] and r[5]["nrc"] == 0x33
    assert r[6]["ok"] and r[7]["values"]["kappa1"] == 5.0
    w = s["diagnostics"]["calibration_writes"][0]
    assert w["applied_s"] is not None and w["applied_s"] < s["shifts"][0]["shift_start_s"]
    mem = json.loads((out / "dtc_memory.json").read_text())
    assert mem["dtcs"]["P0717"]["status"] & 0x20 == 0  # cleared, and the fault did not come back
    # the review reassembles the ISO-TP traffic of the trace and lists every exchange
    from hil_scripts.results.review import review
    rs, _ = review(out / "trace.log", tmp_path / "review", plots=False)
    ex = rs["diagnostic_exchanges"]
    first = next(i for i, e in enumerate(ex) if e["response"] is not None)
    assert all(e["detail"] == "0x0100 sim_time" for e in ex[:first])  # the tester's polls before power-on
    ex = ex[first:]
    assert all(e["response"] is not None for e in ex), [e for e in ex if e["response"] is None]
    reads = [e for e in ex if e["service"].startswith("0x19") and "mask 0x2F" in e["detail"]]
    assert "P0717 0x2" in reads[0]["outcome"] and reads[1]["outcome"] == "positive: no DTC"
    assert any(e["service"].startswith("0x14") and e["detail"] == "all DTCs" for e in ex)
    writes = [e for e in ex if e["service"].startswith("0x2E")]
    assert [w["outcome"] for w in writes] == ["NRC 0x33 SecurityAccessDenied", "positive (3 bytes)"]
    assert writes[0]["detail"] == "0x0200 kappa1 = 5"
    assert all(0 <= e["response_ms"] < 1000 for e in ex)
    md = (tmp_path / "review" / "report.md").read_text()
    assert "## Diagnostic exchanges" in md and "| 0x2E WriteDataByIdentifier | 0x0200 kappa1 = 5 |" in md


KILL_SCRIPT = """\
wait 0.7
dtc
wait 2.2
dtc
read sim_time
"""


@pytest.mark.realtime
def test_dtc_survives_a_killed_and_restarted_tcu(request, tmp_path):
    script = tmp_path / "diag.txt"
    script.write_text(KILL_SCRIPT)

    def attempt(i):
        out = tmp_path / f"try{i}"
        s = hil_run(out, mode="realtime", extra=("--fault", "stop:PLANT_Speeds@0.5s+100ms", "--diag", str(script),
                                                 "--kill", "tcu@1.6", "--restart", "tcu@1.8"), check=False)
        if "_failed" in s:
            return s, [f"run failed (exit {s['_returncode']}): {s['_failed']}"]
        r = by_line(s)
        why = [] if len(r) == 5 and all(x["ok"] for x in r.values()) else [f"script results {r}"]
        # the test is about a new operation cycle starting clean: a speed timeout after the
        # restart (a pause of the plant's vCPU) would set this cycle's bits again, so such a
        # run cannot show it and is a miss, not a pass
        again = [f for f in s.get("faults", []) if f["kind"] == "timeout" and f["message"] == "PLANT_Speeds"
                 and (f.get("last_s") or 0) > 1.8]
        why += [f"PLANT_Speeds timed out again after the restart: {again}"] if again else []
        return s, why + host_disturbance(s)
    s = retry(request, attempt)
    r = by_line(s)
    before = {d["code"]: d for d in r[2]["dtcs"]}["P0717"]
    after = {d["code"]: d for d in r[4]["dtcs"]}["P0717"]
    assert "confirmedDTC" in before["status_bits"] and "confirmedDTC" in after["status_bits"]
    assert after["snapshot"] == before["snapshot"]  # the freeze frame of the first failure
    assert s["diagnostics"]["operation_cycle"] == 2 and s["diagnostics"]["loaded_from_nvm"]
    assert "testFailedThisOperationCycle" not in after["status_bits"], after  # a new operation cycle


def test_diag_cli_without_a_tcu_says_so_in_one_line():
    import subprocess
    import sys

    from dbc.netns import netns_command
    argv = [sys.executable, "-m", "hil_scripts.cli", "diag", "--timeout", "0.3", "--interface", "udp_multicast",
            "read", "vin"]
    done = subprocess.run(netns_command(argv), capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip() == ("tcu-hil diag: error: diag read: expected a response on 0x7E9 within 0.3 s, "
                                   "got none (is the TCU running on this bus?)")


def test_bad_diag_script_is_one_error_before_the_run(tmp_path):
    import subprocess
    import sys
    bad = tmp_path / "bad.txt"
    bad.write_text("wait 0.5\nwrite kappa1\n")
    done = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "run", "--diag", str(bad), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tcu-hil run: error: diag script {bad} line 2: expected a "
                                                   "tcu-hil diag command"), done.stderr
    assert not (tmp_path / "out").exists()


LOCKSTEP_SCRIPT = """\
wait 0.3
write kappa1 10
read kappa1
write downshift_speed_kmh 9,12,19,29,31
read downshift_speed_kmh
"""


def test_lockstep_run_with_a_written_gain_replays_identically(tmp_path):
    """A lockstep run in which a tester writes a gain before the shift: the shift is the offline
    one with that gain, and `tcu-hil replay` of its trace (the UDS requests go to the replayed
    TCU's server, the seeds taken from the trace) gives the very commands, bit for bit."""
    import re
    from pathlib import Path
    script = tmp_path / "diag.txt"
    script.write_text(LOCKSTEP_SCRIPT)
    # a launch 2 s later than nominal: the shift at ~4.4 s of SimTime, ~1.6 s of wall time after
    # the start, leaves the tester ample time to write before it however slow the machine is
    scen = tmp_path / "late_launch.toml"
    nominal = (Path(__file__).resolve().parents[1] / "plant_emulator" / "scenarios" / "nominal.toml").read_text()
    scen.write_text(re.sub(r"(?m)^launch_delay_s = .*$", "launch_delay_s = 2.2", nominal))
    out = tmp_path / "run"
    s = hil_run(out, mode="lockstep", scenario=str(scen), extra=("--diag", str(script)))
    r = by_line(s)
    assert r[2]["ok"] and r[3]["values"]["kappa1"] == 10.0, r
    assert r[4]["ok"] and r[5]["values"]["downshift_speed_kmh"] == [9.0, 12.0, 19.0, 29.0, 31.0], r
    cal_new = load_calibration().replace(slip_controller={"kappa1_per_s": 10.0})
    ref = summarize(simulate(load_scenario(scen), cal_new, "ofb-int"))
    assert s["max_abs_slip_error_rad_s"] == pytest.approx(ref["max_abs_slip_error_rad_s"], abs=0.05)
    from hil_scripts.trace.replay import replay
    from hil_scripts.trace.reader import read_trace
    from dbc import load_database
    from tcu.phases import ControllerKind
    res = replay(read_trace(out / "trace.log"), load_calibration(), ControllerKind.OFB_INT, load_database()).report()
    assert res["identical"], res["first_divergence_by_signal_s"]
    assert res["valve_cmd_frames_identical"] == res["valve_cmd_frames_compared"] > 3000
    d = res["diagnostics"]
    assert [w["name"] for w in d["calibration_writes"]] == ["kappa1", "downshift_speed_kmh"]
    assert all(w["applied_s"] for w in d["calibration_writes"])


def test_a_late_answer_to_an_earlier_request_does_not_end_the_script():
    """A response that arrives after its request timed out can meet the next request:
    udsoncan raises UnexpectedResponseException. The command runs once more (and the script
    goes on) after the answers still in flight are dropped; twice in a row, it is recorded as
    failed, not a crash of the tester."""
    from types import SimpleNamespace

    from udsoncan import Response
    from udsoncan.exceptions import UnexpectedResponseException

    from hil_scripts.uds.commands import execute, parse_script

    class Client:
        def __init__(self, stale):
            self.stale, self.calls, self.emptied = stale, 0, 0
            self.conn = SimpleNamespace(empty_rxqueue=self.empty)

        def empty(self):
            self.emptied += 1

        def clear_dtc(self, group):
            self.calls += 1
            if self.calls <= self.stale:
                raise UnexpectedResponseException(Response(), "service ID 0x62, expected 0x54")
            return SimpleNamespace(positive=True)

    (_, clear), = parse_script("clear\n", "test")
    once = Client(stale=1)
    r = execute(once, clear)
    assert r["ok"] and once.calls == 2 and len(r["stale_responses"]) == 1
    assert once.emptied == 1  # the late answers were let in and dropped before the retry
    twice = Client(stale=2)
    r = execute(twice, clear)
    assert not r["ok"] and "unexpected response twice" in r["error"] and twice.calls == 2
