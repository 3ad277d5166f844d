"""XCP beside a run: `tcu-hil run --xcp SCRIPT` starts a master process (pyxcp, unmodified,
hil_scripts.xcp.script) on the run's bus, against the TCU process, in a private network
namespace over udp_multicast. The exchange of issue 22: connect (EPK checked), fetch the A2L
over GET_ID type 4, unlock, read kappa1 and compare it with the calibration, write kappa1 on
the working page (a wild value refused with ERR_OUT_OF_RANGE), a DAQ list of 8 signals on the
1 ms event for the whole shift, then the reference page. Checked: the shift's max
slip error follows the written gain (as the UDS write's does, tests/test_diag_run.py), no DTO
is lost (the master has as many samples as the TCU stepped while the list ran), every DAQ value equals
the TCU_Debug value of the same tick within the A2L's and the DBC's resolution, the switch to
the reference page is applied after the shift, the MF4 opens in asammdf with units, and the
lockstep trace replays to identical commands. A realtime run may miss once (tests/realtime.py)
(the machine is shared), each miss reported; the last miss fails."""
from __future__ import annotations

import json

import can
import numpy as np
import pytest

from dbc.profiles import get_profile
from hil_scripts.sim.closed_loop import simulate
from hil_scripts.results.metrics import summarize
from hil_scripts.xcp.mf4 import read_mf4
from plant_emulator import load_scenario
from tcu.calibration import load_calibration
from tcu.xcp.memory_map import MemoryMap

from .realtime import loop_misses, retry
from .test_hil_run import hil_run, netns_unavailable_reason, node_record

pytestmark = pytest.mark.skipif(netns_unavailable_reason() is not None,
                                reason=f"needs a private network namespace: {netns_unavailable_reason()}")

KAPPA1 = 5.0  # as tests/test_diag_run.py: a gain the shift shows
DEBUG_SIGNALS = {"slip_ref_rad_s": "SlipRef", "slip_error_rad_s": "SlipError", "pressure_b_est_kpa": "PressureB_Est",
                 "pressure_b_des_kpa": "PressureB_Des", "integral_state": "IntegralState"}
# 8 signals (15 bytes: 3 DTOs a ms on classic CAN)
SIGNALS = (*DEBUG_SIGNALS, "valve_b_current_a", "slip_rad_s", "shift_phase")
ALL_SIGNALS = tuple(e.name for e in MemoryMap(load_calibration()).measurements)


def script(signals=SIGNALS, stop_s: float = 3.45) -> str:
    """The A2L is fetched after the shift (it begins 2.6 s into the run, too soon for a realtime
    pyxcp to fetch 47 kB first, and with the DAQ list's 5 DTOs a ms it takes pyxcp 5-10 s)."""
    return ("connect\nunlock\nread kappa1_per_s\n"
            f"write kappa1_per_s {KAPPA1:g}\nwrite kappa1_per_s 1e9\nread kappa1_per_s\n"
            f"daq start {' '.join(signals)} --event 1ms\nwait {stop_s:g}\ndaq stop daq.mf4\nfetch-a2l\n"
            "page all reference\nread kappa1_per_s\ndisconnect\n")


REFUSED_LINE, DAQ_STOP_LINE, FETCH_LINE = 5, 9, 10  # the wild write; the DAQ's result; the A2L


@pytest.fixture(scope="module")
def references():
    cal = load_calibration()
    new = summarize(simulate(load_scenario("nominal"), cal.replace(slip_controller={"kappa1_per_s": KAPPA1}),
                             "ofb-int"))["max_abs_slip_error_rad_s"]
    default = summarize(simulate(load_scenario("nominal"), cal, "ofb-int"))["max_abs_slip_error_rad_s"]
    assert new - default > 1.5  # the written gain is one the shift shows
    return new, default


def debug_by_tick(out, profile: str) -> dict[int, dict]:
    """TCU_Debug of each tick. Lockstep: the i-th frame in the trace belongs to the i-th step
    that sent one. Realtime: the step whose command (its send time in the TCU's own log,
    nodes/tcu.npz) came last before the frame, which the TCU sends after its tick's command;
    the recorder (normal priority) may drop frames on a loaded host, and its trace then has
    gaps."""
    db = get_profile(profile).database()
    msg = db.get_message_by_name("TCU_Debug")
    frames = [m for m in can.LogReader(str(out / "trace.log")) if m.arbitration_id == msg.frame_id]
    log = node_record(out, "tcu")
    ticks = np.round(log["t_s"] / 1e-3).astype(int)
    period = max(1, round((msg.cycle_time or 1)))
    if np.all(np.isnan(log["cmd_wall_s"])) or json.loads((out / "summary.json").read_text())["mode"] == "lockstep":
        sent = [k for k in ticks if k % period == 0]
        return {k: msg.decode(bytes(f.data), decode_choices=False) for k, f in zip(sent, frames)} \
            if len(frames) <= len(sent) else {}
    wall = log["cmd_wall_s"]
    ok = ~np.isnan(wall)
    wall, ticks = wall[ok], ticks[ok]
    out_ = {}
    for f in frames:
        i = int(np.searchsorted(wall, f.timestamp, side="right")) - 1
        if i >= 0 and ticks[i] % period == 0 and ticks[i] not in out_:
            out_[int(ticks[i])] = msg.decode(bytes(f.data), decode_choices=False)
    return out_


def misses_of(out, s: dict, profile: str, ref_new: float, signals=SIGNALS, *,
              metric: str = "max_abs_slip_error_rad_s", tol: float = 0.5) -> list[str]:
    """What is wrong with a run of script(): ``metric`` of the shift within ``tol`` of
    ``ref_new``, the offline figure with the written gain (a short shift shows it in the RMS
    error, the max error hardly moves: tests/test_vcan_vm.py)."""
    why = []
    lines = {r["line"]: r for r in s.get("xcp_script", [])}
    if len(lines) != 13:
        return [f"script results {len(lines)} of 13: {lines}"]
    wrong = {k: r for k, r in lines.items() if bool(r["ok"]) is (k == REFUSED_LINE)}
    if wrong:
        why.append(f"lines not answered as expected: {wrong}")
    if "ERR_OUT_OF_RANGE" not in lines[REFUSED_LINE].get("error", ""):
        why.append(f"wild write: {lines[REFUSED_LINE]}")
    cal_k1 = load_calibration().slip_controller.kappa1_per_s
    if abs(lines[3]["values"][0] - cal_k1) > 1e-5 * cal_k1 or lines[6]["values"] != [KAPPA1] \
            or abs(lines[12]["values"][0] - cal_k1) > 1e-5 * cal_k1:
        why.append(f"kappa1 read {lines[3]['values']}, {lines[6]['values']}, {lines[12]['values']} (cal {cal_k1})")
    if not lines[1]["epk_matches"] or not lines[FETCH_LINE]["matches"]:
        why.append("EPK or fetched A2L differ from the generated")
    if s["_returncode"] != 0 or not s["shift_completed"]:
        why.append(f"shift not completed (exit {s['_returncode']})")
    err = s.get(metric)
    if err is None or abs(err - ref_new) > tol:
        why.append(f"{metric} {err} not within {tol:g} of the written gain's {ref_new:.2f}")
    # the reference page: applied after the shift
    applied = (s.get("xcp") or {}).get("calibrations_applied", [])
    if [a["ecu_page"] for a in applied] != [1, 0] or applied[1]["at_step"] < s["shift_end_s"] * 1000:
        why.append(f"page calibrations applied {applied} (shift end {s.get('shift_end_s')})")
    # DAQ: the whole shift, nothing lost, values = TCU_Debug of the same tick
    # no DTO lost: as many samples as the TCU stepped while the list ran (a realtime TCU skips a
    # late tick: no step, no sample), over the whole shift
    d, tcu = lines[DAQ_STOP_LINE], (s.get("xcp") or {}).get("daq_lists", [{}])[0]
    ticks = np.round(node_record(out, "tcu")["t_s"] / 1e-3).astype(int)
    stepped = int(np.sum((ticks >= tcu.get("first_tick", 0)) & (ticks <= tcu.get("last_tick", -1))))
    if d["samples"] != tcu.get("samples") or tcu["samples"] != stepped \
            or not tcu["first_tick"] <= s["shift_start_s"] * 1000 or not tcu["last_tick"] >= s["shift_end_s"] * 1000:
        why.append(f"DAQ {d} (TCU: {tcu}, {stepped} steps) does not cover the shift "
                   f"{s['shift_start_s']}..{s['shift_end_s']} without loss")
        return why
    why += daq_vs_debug(out, profile, signals, tcu["first_tick"])
    return why


def daq_vs_debug(out, profile: str, signals, first_tick: int) -> list[str]:
    mf4 = read_mf4(out / "daq.mf4")
    missing = [n for n in signals if n not in mf4]
    if missing:
        return [f"MF4 lacks {missing}"]
    mmap = MemoryMap(load_calibration())
    units = {n: mf4[n][2] for n in signals}
    if any(units[n] != mmap.by_name[n].unit for n in signals):
        return [f"MF4 units {units}"]
    dbg = debug_by_tick(out, profile)
    if not dbg:
        return ["more TCU_Debug frames than TCU steps"]
    msg = get_profile(profile).database().get_message_by_name("TCU_Debug")
    # the DTOs' slave timestamps (pyxcp counts them from the first sample)
    ticks = first_tick + np.round(mf4[signals[0]][0] / 1e-3).astype(int)
    bad, compared = [], 0
    for name, sig_name in DEBUG_SIGNALS.items():
        if name not in signals:
            continue
        sig = msg.get_signal_by_name(sig_name)
        tol = sig.scale / 2 + mmap.by_name[name].factor / 2 + 1e-9
        for k, v in zip(ticks, mf4[name][1]):
            row = dbg.get(int(k))
            if row is None:
                continue
            ref = row[sig_name]
            if not sig.minimum < ref < sig.maximum:
                continue  # clipped to the DBC's range
            compared += 1
            if abs(v - ref) > tol:
                bad.append((name, int(k), float(v), ref))
    if bad or compared < 1000:
        return [f"DAQ vs TCU_Debug: {len(bad)} differ of {compared}: {bad[:5]}"]
    return []


def test_xcp_beside_a_lockstep_run_and_its_replay(tmp_path, references):
    from hil_scripts.results.replay_report import run_replay
    (tmp_path / "x.txt").write_text(script())
    out = tmp_path / "run"
    # after the shift: the A2L fetch and the reference page
    s = hil_run(out, mode="lockstep", extra=("--xcp", str(tmp_path / "x.txt"), "--after-shift", "3"), check=False)
    assert not misses_of(out, s, "classic-1m", references[0])
    rep = run_replay(out / "trace.log", tmp_path / "replay", plots=False)
    assert rep["mode"] == "lockstep" and rep["identical"] and rep["first_divergence_s"] is None
    # the replay applied the written gain at the same step: without it the commands differ
    assert rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"] > 3000


@pytest.mark.realtime
def test_xcp_beside_a_realtime_run(request, tmp_path, references):
    (tmp_path / "x.txt").write_text(script())

    def attempt(i):
        out = tmp_path / f"try{i}"
        # a longer run: the A2L after the shift (5-10 s of UPLOADs; 6 s were too few in a slow
        # hour), the reference page after it
        s = hil_run(out, mode="realtime", extra=("--xcp", str(tmp_path / "x.txt"), "--after-shift", "10"), check=False)
        if "_failed" in s:
            return s, [f"run failed (exit {s['_returncode']}): {s['_failed']}"]
        return s, misses_of(out, s, "classic-1m", references[0]) + loop_misses(s)
    retry(request, attempt)


def test_xcp_on_fd_secoc_with_one_dto_a_tick(tmp_path, references):
    """fd-secoc: MAX_CTO/MAX_DTO 64; all 20 measurements (41 bytes with PID and timestamp)
    travel in ONE DTO a tick, a 48-byte FD frame."""
    (tmp_path / "x.txt").write_text(script(ALL_SIGNALS))
    out = tmp_path / "run"
    s = hil_run(out, mode="lockstep", extra=("--xcp", str(tmp_path / "x.txt"), "--bus-profile", "fd-secoc",
                                             "--after-shift", "3"), check=False)
    assert not misses_of(out, s, "fd-secoc", references[0], ALL_SIGNALS)
    dtos = [m for m in can.LogReader(str(out / "trace.log")) if m.arbitration_id == 0x7F1 and m.data[0] < 0xFC]
    assert dtos and all(m.is_fd and len(m.data) == 48 for m in dtos)
    d = {r["line"]: r for r in s["xcp_script"]}[DAQ_STOP_LINE]
    assert len(dtos) == d["samples"]  # one DTO per sample
    assert json.loads((out / "nodes" / "xcp.jsonl").read_text().splitlines()[0])["max_dto"] == 64
