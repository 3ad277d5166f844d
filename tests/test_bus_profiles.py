"""Bus profiles (classic-500k, fd-secoc): load per profile, SecOC, and end-to-end runs.

Tolerances: the profiles' runs must track within 0.5 rad/s of classic-1m lockstep (which
equals the offline simulation, tests/test_hil_run.py), with no E2E or SecOC rejection.
Realtime runs may miss once on this shared machine (VM pauses); tests/realtime.py retries and reports.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from cantools.autosar.secoc import apply_authenticator
from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from dbc.busload import bus_load
from dbc.codec import Codec
from dbc.netns import netns_unavailable_reason
from dbc.profiles import PROFILES, get_profile
from dbc.secoc import (Authenticator, SecOCSender, SecOCStatus, cantools_properties, load_key, new_key,
                       secoc_spec_of, write_key)
from hil_scripts.sim.closed_loop import simulate
from hil_scripts.results.metrics import summarize
from plant_emulator import load_scenario
from tcu.calibration import load_calibration

from .realtime import loop_misses, retry
from .test_golden import lockstep_figure
from .test_hil_run import LOCKSTEP_VS_OFFLINE_RAD_S, hil_run

ROOT = Path(__file__).resolve().parents[1]
needs_netns = pytest.mark.skipif(netns_unavailable_reason() is not None,
                                 reason=f"needs a private network namespace: {netns_unavailable_reason()}")
FD = get_profile("fd-secoc")


# --- bus load ------------------------------------------------------------------------------
def test_each_profile_within_its_load_limit():
    loads = {p.name: bus_load(p.database()).total_load(p.nominal_bitrate_bps, p.data_bitrate_bps)
             for p in PROFILES.values()}
    assert loads["classic-500k"] <= 0.70 and get_profile("classic-500k").nominal_bitrate_bps == 500_000
    assert loads["fd-secoc"] <= 0.50 and FD.data_bitrate_bps == 2_000_000
    assert loads["classic-1m"] == pytest.approx(0.6755)  # 0.662 before DRIVER_Demand


def test_frame_times_counted_independently():
    """One frame of each kind, field by field, written out here by hand."""
    loads = {m.name: m for m in bus_load(FD.database()).messages}
    # classic 8-byte frame, 11-bit ID: SOF 1, ID 11, RTR 1, IDE 1, r0 1, DLC 4, data 64, CRC 15
    # = 98 stuffable bits -> at most (98 - 1) // 4 = 24 stuff bits; CRC del 1, ACK 2, EOF 7, IFS 3
    classic = 98 + 24 + 1 + 2 + 7 + 3
    assert loads["DIAG_TCU_Response"].frame_time_s(500_000, 2_000_000) == pytest.approx(classic / 500e3)
    # FD 12 bytes with BRS: nominal SOF, ID 11, RRS, IDE, FDF, res, BRS = 17 (+4 stuff), then
    # CRC del, ACK, ACK del, EOF 7, IFS 3 = 13; data ESI, DLC 4, 96 data bits = 101 (+26 stuff),
    # stuff count 4, CRC-17, 6 fixed stuff bits
    nominal, data = 17 + 4 + 13, 101 + 26 + 4 + 17 + 6
    assert loads["PLANT_Speeds"].frame_time_s(500_000, 2_000_000) == pytest.approx(nominal / 500e3 + data / 2e6)
    # FD 16 bytes: 128 data bits + 5 = 133 (+34 stuff), CRC-17 still
    data16 = 133 + 34 + 4 + 17 + 6
    assert loads["PLANT_Truth"].frame_time_s(500_000, 2_000_000) == pytest.approx(nominal / 500e3 + data16 / 2e6)


def test_names_are_the_contract_in_every_profile():
    base = {m.name: {s.name for s in m.signals} for m in get_profile("classic-1m").database().messages}
    for p in PROFILES.values():
        db = p.database()
        sigs = {s.name for m in db.messages for s in m.signals if not s.name.endswith(("_CRC", "_Counter"))}
        want = {s for ss in base.values() for s in ss if not s.endswith(("_CRC", "_Counter"))}
        assert sigs == want, p.name  # every signal somewhere, under its name
        for m in db.messages:
            assert m.name in base, (p.name, m.name)


# --- SecOC ---------------------------------------------------------------------------------
def test_mac_layout_equals_cantools_helper():
    key = new_key()
    auth = Authenticator(key)
    for m in FD.database().messages:
        spec = secoc_spec_of(m)
        if spec is None:
            continue
        payload = bytes(range(1, spec.payload_length + 1))
        m2 = m.__class__(frame_id=m.frame_id, name=m.name, length=m.length, signals=[], is_fd=True)
        m2.autosar = AutosarMessageSpecifics()
        m2.autosar._secoc = cantools_properties(spec)
        ref = apply_authenticator(payload + bytes(spec.trailer_bytes), m2,
                                  lambda _m, data, _fv: _library_cmac(key, data), 0x012345)
        assert SecOCSender(spec, auth).secure(payload, 0x012345) == bytes(ref), m.name


def _library_cmac(key: bytes, data: bytes) -> bytes:
    c = CMAC(algorithms.AES128(key))
    c.update(data)
    return c.finalize()


def test_cmac_equals_the_library_and_rfc_4493():
    """Authenticator's one-block CMAC (AES-ECB and the subkeys) against cryptography's CMAC for
    every length up to 40 bytes, and RFC 4493's examples 1 and 2 (0 and 16 bytes)."""
    rfc = Authenticator(bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c"))
    assert rfc.mac(b"").hex() == "bb1d6929e95937287fa37d129b756746"
    assert rfc.mac(bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")).hex() == "070a16b46b4d4144f79bdd9dd04a287c"
    rng = np.random.default_rng(4493)
    for _ in range(50):
        key = rng.bytes(16)
        auth = Authenticator(key)
        for n in range(41):
            data = rng.bytes(n)
            assert auth.mac(data) == _library_cmac(key, data), n


def _speeds(codec, fv):
    return codec.frame("PLANT_Speeds", {"TurbineSpeed": 300.0, "ClutchBSlip": 40.0, "EngineSpeed": 310.0}, fv)


def test_verifier_rejects_replay_other_key_and_resyncs_after_restarts():
    db, key = FD.database(), new_key()
    tx, rx = Codec(db, secoc_key=key), Codec(db, secoc_key=key, start_s=0.0)
    frames = [_speeds(tx, k) for k in range(400)]
    for k, f in enumerate(frames[:300]):
        assert rx.decode_frame(f, k * 1e-3).valid
    v = rx.secoc_verifiers["PLANT_Speeds"]
    # a replay, recent or old: its freshness is rebuilt near now, never above the last accepted
    # (stale), or to a value its MAC was not made for
    assert rx.decode_frame(frames[290], 0.300).secoc is SecOCStatus.STALE
    assert rx.decode_frame(frames[5], 0.300).secoc in (SecOCStatus.STALE, SecOCStatus.MAC_ERROR)
    assert rx.decode_frame(frames[100], 0.300).secoc in (SecOCStatus.STALE, SecOCStatus.MAC_ERROR)
    # another key, a freshness it guessed right
    other = Codec(db, secoc_key=new_key())
    assert rx.decode_frame(_speeds(other, 300), 0.300).secoc is SecOCStatus.MAC_ERROR
    assert rx.decode_frame(frames[300], 0.300).valid  # the genuine sequence goes on
    # the plant restarts with epoch 1: its steps begin at 0 again, and resynchronise
    tx2 = Codec(db, secoc_key=key)
    ok = [rx.decode_frame(_speeds(tx2, (1 << 24) | k), 0.301 + k * 1e-3).secoc is SecOCStatus.OK for k in range(6)]
    assert ok[:3] == [False] * 3 and all(ok[3:])  # (E2E then drops one more: its counter restarted too)
    assert v.counts["resyncs"] == 1
    # a restarted receiver (no reference) takes the hint from SimTime; the MAC decides
    rx2 = Codec(db, secoc_key=key, start_s=0.0)
    rx2.secoc_verifiers["PLANT_Speeds"].hint = 5000
    assert rx2.decode_frame(_speeds(tx, 5001), 5.001).valid


def test_verifier_rejects_withheld_frames_sent_late_even_after_a_forced_resync_and_spoofed_hint():
    """The freshness window attacked (docs/secoc.md): a frame kept off the wire and sent
    later. Frames 300.. are withheld: nothing newer than 299 is accepted, so only the late
    check can stop them. (The verifier before it accepted each of the frames asserted LATE
    here.)"""
    db, key = FD.database(), new_key()
    tx = Codec(db, secoc_key=key)
    frames = [_speeds(tx, k) for k in range(700)]

    def receiver():  # the TCU's kind: no expectation of its own, the last value and the time since
        rx = Codec(db, secoc_key=key, start_s=0.0)
        for k in range(300):
            assert rx.decode_frame(frames[k], k * 1e-3).valid
        return rx, rx.secoc_verifiers["PLANT_Speeds"]

    rx, v = receiver()
    # within the latency budget (3 steps, the timeout): frame 300 two steps late is taken ...
    assert rx.decode_frame(frames[300], 0.302).valid
    # ... one withheld 20 ms is not, nor are those withheld after it; the genuine goes on
    rx, v = receiver()
    for k in range(300, 330):
        assert rx.decode_frame(frames[k], (k + 20) * 1e-3).secoc is SecOCStatus.LATE, k
    assert rx.decode_frame(frames[350], 0.350).secoc is SecOCStatus.OK and v.counts["late"] == 30
    # a withheld frame sent after newer ones is a replay (stale)
    assert rx.decode_frame(frames[330], 0.351).secoc is SecOCStatus.STALE
    # 150 ms late (beyond the +-128 steps its wire bits are rebuilt in), after three rejections
    # in a row (the receiver resynchronises) and with the hint spoofed to its step: the hint
    # picks the right candidate, its MAC verifies, and it is rejected as late
    rx, v = receiver()
    for k in range(296, 299):
        assert not rx.decode_frame(frames[k], 0.449).valid  # stale: forcing the resynchronisation
    assert v.in_a_row >= 3
    v.hint = 300
    assert rx.decode_frame(frames[300], 0.450).secoc is SecOCStatus.LATE
    assert v.counts["late"] == 1 and v.counts["resyncs"] == 0
    v.hint = 450
    assert rx.decode_frame(frames[450], 0.450).secoc is SecOCStatus.OK  # genuine, resynchronised on its true hint
    # the plant's kind: it expects its own step
    rx = Codec(db, secoc_key=key, start_s=0.0)
    pv = rx.secoc_verifiers["PLANT_Speeds"]
    for k in range(300):
        pv.expect = k
        assert rx.decode_frame(frames[k], k * 1e-3).valid
    pv.expect = 320
    assert rx.decode_frame(frames[300], 0.320).secoc is SecOCStatus.LATE
    pv.expect = 302
    assert rx.decode_frame(frames[300], 0.302).valid  # 2 steps: latency, taken


def test_tcu_lockstep_takes_no_step_on_another_steps_secured_speeds():
    """A replayed or late-sent PLANT_Speeds (its freshness bits another step's) marks no TCU
    step in lockstep; the genuine one and a corrupted one of this step do."""
    from tcu.node import TcuNode
    key = new_key()
    tx = Codec(FD.database(), secoc_key=key)
    node = TcuNode(load_calibration(), "ofb-int", mode="lockstep", profile="fd-secoc", secoc_key=key)
    frames = [_speeds(tx, k) for k in range(5)]
    assert list(node.lockstep_steps(frames[0])) == [0]
    node.compute(0, 0.0)
    assert list(node.lockstep_steps(frames[0])) == []  # step 0's again: a replay
    bad = can.Message(arbitration_id=frames[1].arbitration_id, data=bytes([frames[1].data[0] ^ 0xFF])
                      + bytes(frames[1].data[1:]), is_fd=True, is_extended_id=False)
    assert list(node.lockstep_steps(bad)) == [1]  # this step's, corrupted: a step (valid or not)


def test_key_files(tmp_path):
    key = new_key()
    p = write_key(tmp_path / "k", key)
    assert oct(p.stat().st_mode & 0o777) == "0o600" and load_key(p) == key
    os.chmod(p, 0o644)
    with pytest.raises(ValueError, match="expected mode 0600"):
        load_key(p)
    (tmp_path / "bad").write_text("xyz\n")
    os.chmod(tmp_path / "bad", 0o600)
    with pytest.raises(ValueError, match="expected 32 hex digits"):
        load_key(tmp_path / "bad")
    assert key.hex() not in repr(Authenticator(key))


def test_codec_refuses_to_send_a_secured_frame_without_key():
    with pytest.raises(ValueError, match="no key"):
        _speeds(Codec(FD.database()), 1)


# --- end to end ----------------------------------------------------------------------------
def run(out: Path, *extra, mode="lockstep", scenario="nominal", check=True) -> dict:
    return hil_run(out, mode=mode, scenario=scenario, extra=extra, check=check)


def rejections(s: dict) -> int:
    return sum(r.get("e2e_rejected", 0) + r.get("secoc_rejected", 0) for n, r in s["frames"].items()
               if not n.startswith("_"))


_REF: dict[str, float] = {}


def reference(scenario: str) -> float:
    if scenario not in _REF:
        _REF[scenario] = summarize(simulate(load_scenario(scenario), load_calibration(), "ofb-int"))[
            "max_abs_slip_error_rad_s"]
    return _REF[scenario]


@pytest.fixture(scope="module")
def nominal_lockstep(tmp_path_factory):
    """The nominal lockstep run of each profile, made once (with a key file in fd-secoc) for
    the tracking test and the replay test: (run folder, key file or None, summary)."""
    made = {}

    def get(profile: str):
        if profile not in made:
            base = tmp_path_factory.mktemp(f"nominal-{profile}")
            key = write_key(base / "key", new_key()) if profile == "fd-secoc" else None
            s = run(base / "run", "--bus-profile", profile, *(["--secoc-key", str(key)] if key else []))
            made[profile] = (base / "run", key, s)
        return made[profile]
    return get


@needs_netns
@pytest.mark.parametrize("profile", ["classic-500k", "fd-secoc"])
@pytest.mark.parametrize("scenario", ["nominal", "heavy", "light"])
def test_lockstep_in_each_profile_tracks_classic_1m(tmp_path, nominal_lockstep, profile, scenario):
    s = nominal_lockstep(profile)[2] if scenario == "nominal" else \
        run(tmp_path / "r", "--bus-profile", profile, scenario=scenario)
    assert s["shift_completed"] and s["bus_profile"] == profile
    # deterministic: the golden figure exactly; and the offline run's up to the DBC's
    # quantization of what the TCU receives
    assert s["max_abs_slip_error_rad_s"] == pytest.approx(lockstep_figure(profile, scenario), rel=0, abs=1e-9)
    assert abs(s["max_abs_slip_error_rad_s"] - reference(scenario)) <= LOCKSTEP_VS_OFFLINE_RAD_S
    assert rejections(s) == 0 and s["faults"] == []


@pytest.mark.realtime
@needs_netns
@pytest.mark.parametrize("profile", ["classic-500k", "fd-secoc"])
def test_realtime_in_each_profile(request, tmp_path, profile):
    def attempt(i):
        s = run(tmp_path / f"r{i}", "--bus-profile", profile, mode="realtime", check=False)
        if "_failed" in s:
            return s, [f"run failed (exit {s['_returncode']}): {s['_failed']}"]
        timeouts = {n: r["timeouts"] for n, r in s["frames"].items() if not n.startswith("_") and r.get("timeouts")}
        why = [] if s["shift_completed"] else ["shift not completed"]
        why += [f"timeouts {timeouts}"] if timeouts else []
        why += [f"{rejections(s)} frames rejected"] if rejections(s) else []
        err = s["max_abs_slip_error_rad_s"]
        if err is None or abs(err - reference("nominal")) > 0.5:
            why.append(f"max slip error {err} not within 0.5 of lockstep {reference('nominal'):.2f}")
        return s, why + loop_misses(s)
    s = retry(request, attempt)
    # the TCU ticks the profile's phase after PLANT_Speeds (fd-secoc later: its time frame
    # comes after the speeds, and both are to be taken, and checked, in the idle time)
    assert s["loop"]["phase_us"] == get_profile(profile).tcu_phase_us == \
        {"classic-500k": 200.0, "fd-secoc": 300.0}[profile]
    # bench loop's SecOC part: measured in both nodes where the profile has SecOC (each secures
    # or verifies a PDU every ms), a share of the codec's time; none in a classic profile
    for node in (s["loop"], s["loop"]["plant"]):
        bd = node["breakdown_us"]
        if get_profile(profile).secured:
            assert 0 < bd["secoc_tick"]["p50"] <= bd["secoc"]["p50"] < bd["codec"]["p50"], bd
        else:
            assert "secoc" not in bd and "secoc_tick" not in bd and bd["codec"]["p50"] > 0, bd


@needs_netns
def test_fd_secoc_attacks_never_move_a_valve_and_review_verifies_with_the_key(tmp_path):
    key = write_key(tmp_path / "key", new_key())
    out = tmp_path / "attacks"
    s = run(out, "--bus-profile", "fd-secoc", "--secoc-key", str(key),
            "--fault", "forge:TCU_ValveCmd@2.6s+0.2s", "--fault", "replay:TCU_ValveCmd@2.8s+0.2s",
            "--fault", "wrongkey:TCU_ValveCmd@3.0s+0.2s", "--fault", "forge:PLANT_Speeds@3.3s+0.3s")
    by_fault = {i["fault"]: i["frames"] for i in s["injected"]["by_injector"]}
    # 0.3 s: the injector, a third node, is paced on the SimTime it hears; starved on a busy
    # machine it sends in bursts, and U1300 is confirmed by three failing 10 ms evaluations
    # in a row (docs/diagnostics.md): 0.1 s left too few windows (status 0x26 once, unconfirmed)
    speeds_forged = by_fault.pop("forge:PLANT_Speeds@3.3s+0.3s")
    injected = {f.split(":")[0]: n for f, n in by_fault.items()}
    assert min(injected.values()) >= 30
    assert s["frames"]["TCU_ValveCmd"]["secoc_rejected"] == sum(injected.values())
    assert s["frames"]["TCU_ValveCmd"]["e2e_rejected"] == 0 and s["shift_completed"]
    # forged speeds at the TCU: rejected, flagged in TCU_Status, and a DTC (U1300) confirmed
    assert speeds_forged >= 15 and s["frames"]["PLANT_Speeds"]["secoc_rejected"] == speeds_forged
    assert s["frames"]["PLANT_Speeds"]["e2e_rejected"] == 0
    assert "U1300" in s["diagnostics"]["dtcs"] and s["diagnostics"]["dtcs"]["U1300"] & 0x08
    tcu, plant = (np.load(out / "nodes" / f"{n}.npz") for n in ("tcu", "plant"))
    sent = set(zip(np.round(tcu["valve_a_current_a"], 4), np.round(tcu["valve_b_current_a"], 4)))
    applied = set(zip(np.round(plant["cmd_a_a"], 4), np.round(plant["cmd_b_a"], 4)))
    assert applied <= sent | {(0.0, 0.0)}
    # flagged on the bus, and counted at the plant
    from hil_scripts.trace.decode import decode_trace
    from hil_scripts.trace.reader import read_trace
    dec = decode_trace(read_trace(out / "trace.log"), FD.database())
    assert max(dec.messages["PLANT_Truth"].signals["CommandSecOCFailed"]) == 1
    assert max(dec.messages["TCU_Status"].signals["Fault_SecOC"]) == 1
    assert key.read_text().strip() not in (out / "trace.log").read_text() + json.dumps(s)
    # review: with the key every MAC is checked (the attacks' frames fail), without it says so
    rv = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "review", str(out / "trace.log"), "--out",
                         str(tmp_path / "rv"), "--no-plots", "--secoc-key", str(key)], cwd=ROOT, capture_output=True,
                        text=True, timeout=120)
    r = json.loads((tmp_path / "rv" / "summary.json").read_text())["secoc"]
    bad = sum(c["mac_errors"] + c["stale"] + c["late"] for c in r["by_message"].values())
    assert r["verified"] and bad == sum(injected.values()) + speeds_forged, rv.stdout
    assert r["by_message"]["PLANT_Speeds"]["verified"] == s["frames"]["PLANT_Speeds"]["sent"]
    rv = subprocess.run([sys.executable, "-m", "hil_scripts.cli", "review", str(out / "trace.log"), "--out",
                         str(tmp_path / "rv2"), "--no-plots"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "SecOC: not verified" in rv.stdout


# The freshness window attacked end to end (docs/secoc.md, docs/faults.md), in the torque and
# inertia phases of the nominal shift (fill 2.62 s, torque 2.77 s, inertia 2.89-3.29 s):
#   1. a frame withheld (kept off the wire) and sent later, within the acceptance window;
#   2. a replay 20 ms late: authentic frames again (genuine ones go on), and frames withheld and
#      sent 20 ms late (the genuine ones kept off the wire meanwhile);
#   3. a forced resynchronisation with the hint spoofed: withheld frames sent 150 ms late, each
#      after three earlier frames again and, on PLANT_Speeds, a PLANT_Truth naming its step.
# Lockstep attacks PLANT_Speeds (the plant's fault bus) and replays TCU_ValveCmd; a withheld
# command would stall lockstep (it is the step marker), so the command's are realtime.
LOCKSTEP_ATTACKS = ("replay:TCU_ValveCmd:20ms@2.80s+0.05s", "replay:PLANT_Speeds:20ms@2.80s+0.05s",
                    "withhold:PLANT_Speeds:2ms@2.86s", "withhold:PLANT_Speeds:20ms@2.95s+50ms",
                    "resync:PLANT_Speeds:150ms@3.05s+0.18s")
REALTIME_ATTACKS = ("replay:TCU_ValveCmd:20ms@2.78s+0.04s", "withhold:TCU_ValveCmd:2ms@2.83s",
                    "withhold:TCU_ValveCmd:20ms@2.90s+50ms", "resync:TCU_ValveCmd:150ms@3.00s+0.18s")
CMD, SPD = ("ValveA_Current", "ValveB_Current"), ("TurbineSpeed", "ClutchBSlip")


def _attack_run(out: Path, key: Path, mode: str, attacks) -> dict:
    return run(out, "--bus-profile", "fd-secoc", "--secoc-key", str(key), "--max-duration", "5",
               *(x for a in attacks for x in ("--fault", a)), mode=mode, check=False)


def _pairs(a, b):
    return [(round(float(x), 4), round(float(y), 4)) for x, y in zip(a, b)]


def _applied_check(out: Path, cm, back: int) -> tuple[list[int], list[int]]:
    """Plant steps whose applied command no genuine frame of the time carried (foreign), and of
    those the ones where it was an attack's frame's value (moved). Row r of nodes/plant.npz
    holds the command applied up to step r, the TCU's of step r-2 (one-sample delay)."""
    from tests.freshness_oracle import foreign_steps
    with np.load(out / "nodes" / "plant.npz") as p:
        return foreign_steps(_pairs(p["cmd_a_a"], p["cmd_b_a"]), p["step"] - 2, cm.genuine, cm.attack_values,
                             back, 2, also={(0.0, 0.0)})


def _secoc_of(out: Path, node: str, name: str) -> dict:
    return json.loads((out / "nodes" / f"{node}.json").read_text())["frames"]["secoc"][name]


def _secoc_seen(s: dict) -> dict:
    return {f["message"]: f["count"] for f in s["faults"] if f["kind"] == "secoc"}


@needs_netns
def test_fd_secoc_freshness_attacks_lockstep_no_attacked_speeds_used_and_review_lists_them(tmp_path):
    """Lockstep: every frame of the attacks (told from the trace with the key by
    tests/freshness_oracle.py) is rejected by the TCU, none is used in its steps
    (nodes/tcu.npz), the 20 ms replayed commands are rejected by the plant, and the review with
    the key lists them. (With the verifier before its late check, the TCU accepted 62 withheld
    PLANT_Speeds frames, 20 and 150 ms old, and used them.)"""
    from hil_scripts.results.review import review
    from hil_scripts.trace.reader import read_trace
    from tests.freshness_oracle import classify, foreign_steps
    key = write_key(tmp_path / "key", new_key())
    out = tmp_path / "ls"
    s = _attack_run(out, key, "lockstep", LOCKSTEP_ATTACKS)
    db, k = FD.database(), load_key(key)
    frames = read_trace(out / "trace.log").frames
    sp, cm = classify(frames, db, k, "PLANT_Speeds", SPD), classify(frames, db, k, "TCU_ValveCmd", CMD)
    # the attacks' frames on the wire: 50 replays of each message; 1 + 50 + 180 withheld speeds,
    # of which 30 + 30 sent while nothing newer had come (late), the rest after newer (stale)
    assert cm.count() == cm.count("stale") == 50 and sp.count("forged") == 0
    assert sp.count("late") == 62 and sp.count("stale") >= 50 + 1 + 20 + 3 * 30
    # the TCU rejects every one (the late ones as late) and accepts every genuine one
    tv = _secoc_of(out, "tcu", "PLANT_Speeds")
    assert tv["verified"] == len(sp.genuine) and tv["late"] == sp.count("late")
    assert tv["mac_errors"] + tv["stale"] + tv["late"] == sp.count() == s["frames"]["PLANT_Speeds"]["secoc_rejected"]
    pv = _secoc_of(out, "plant", "TCU_ValveCmd")
    assert pv["stale"] == cm.count() and pv["verified"] == len(cm.genuine) and pv["mac_errors"] + pv["late"] == 0
    # no step of the TCU read an attack's speeds (nor any value no genuine frame had: held
    # values aside), no step of the plant applied an attack's command
    with np.load(out / "nodes" / "tcu.npz") as t:
        used = _pairs(t["in_turbine_speed_rad_s"], t["in_slip_rad_s"])
        foreign, moved = foreign_steps(used, t["sample_step"], sp.genuine, sp.attack_values, 3, 0,
                                       also={(0.0, 0.0)})
    assert moved == [] and foreign == []
    assert _applied_check(out, cm, 3) == ([], [])
    # the safe reaction: no valid speeds for the withheld 20 ms -> speed timeout -> abort ramp
    assert any(f["kind"] == "tcu-phase" and f["message"] == "abort_ramp" for f in s["faults"])
    # the run's faults (faults_seen with the key) and the review with the key list every one
    assert _secoc_seen(s) == {"PLANT_Speeds": sp.count(), "TCU_ValveCmd": cm.count()}
    rv, _ = review(out / "trace.log", tmp_path / "rv", plots=False, secoc_key=key)
    by = rv["secoc"]["by_message"]
    for name, c in (("PLANT_Speeds", sp), ("TCU_ValveCmd", cm)):
        assert by[name]["mac_errors"] + by[name]["stale"] + by[name]["late"] == c.count(), (name, by[name])
        assert by[name]["verified"] == len(c.genuine)
    assert _secoc_seen(rv) == _secoc_seen(s) and rv["trace"]["plant_restarts_s"] == []


@pytest.mark.realtime
@needs_netns
def test_fd_secoc_freshness_attacks_realtime_never_move_a_valve(request, tmp_path):
    """Realtime: the attacks on TCU_ValveCmd. Every attack's frame is rejected by the plant and
    no applied command (nodes/plant.npz) is one of theirs. (With the verifier before its late
    check, the plant accepted 62 withheld commands, 20 and 150 ms old, and applied them: 46 to
    62 steps with an attack's value, up to 0.76 A from what the TCU sent, in two runs.) A try
    whose counts a host pause or the recorder disturbed is a miss, tried again; an attack's
    command applied fails at once."""
    from hil_scripts.trace.reader import read_trace
    from hil_scripts.trace.replay import first_tick_index
    from tests.freshness_oracle import classify
    key = write_key(tmp_path / "key", new_key())
    db, k = FD.database(), load_key(key)
    CMD_ID = db.get_message_by_name("TCU_ValveCmd").frame_id

    def attempt(i):
        out = tmp_path / f"rt{i}"
        s = _attack_run(out, key, "realtime", REALTIME_ATTACKS)
        frames = read_trace(out / "trace.log").frames
        cm = classify(frames, db, k, "TCU_ValveCmd", CMD)
        foreign, moved = _applied_check(out, cm, 8)
        assert moved == [], f"try {i}: an attack's command applied at steps {moved}"
        pv = _secoc_of(out, "plant", "TCU_ValveCmd")
        cmd_frames = s["frames"]["TCU_ValveCmd"]
        why = [] if cmd_frames["in_trace"] == cmd_frames["received"] else [f"trace lost frames: {cmd_frames}"]
        # 40 replays, 1 + 50 + 180 withheld, ~30 + 30 of them sent while nothing newer had come
        # (how many of the TCU's ticks fall in a window moves with the host's pauses)
        if not (cm.count("stale") >= 40 + 1 + 20 + 3 * 30 and cm.count("late") >= 50 and cm.count("forged") == 0):
            why.append(f"attacks on the wire {cm.count('stale')} stale, {cm.count('late')} late")
        # + the power-on commands (every period until the plant's first speeds): those before
        # the trace has a time are not classified, and they share steps with the first ticks
        first = first_tick_index(frames, CMD_ID, {m.frame_id: m for m in db.messages}) or 0
        n_on = sum(m.arbitration_id == CMD_ID for m in frames[:first])
        if pv["mac_errors"] + pv["stale"] + pv["late"] != cm.count() or \
                not 0 <= pv["verified"] - len(cm.genuine) <= n_on:
            why.append(f"plant {pv} against {cm.count()} attacks, {len(cm.genuine)} genuine (+ {n_on} power-on)")
        if pv["late"] < 50 or _secoc_seen(s).get("TCU_ValveCmd") != cm.count():
            why.append(f"late {pv['late']}, faults_seen {_secoc_seen(s)}")
        if foreign:
            why.append(f"applied values no genuine command of the time had at {foreign[:5]}")
        return out, why + loop_misses(s)

    out = retry(request, attempt)
    # the safe reaction while only withheld commands come: command timeout, valves de-energized
    with np.load(out / "nodes" / "plant.npz") as p:
        t = p["step"] * 1e-3
        assert p["deenergized"][(t > 2.91) & (t < 2.95)].all()


@needs_netns
def test_e2e_valid_forger_gets_through_in_classic_1m(tmp_path):
    """Why fd-secoc exists: E2E alone cannot tell a forger that follows the counter."""
    out = tmp_path / "forge"
    run(out, "--fault", "forge:TCU_ValveCmd@2.6s+0.2s", check=False)
    plant = np.load(out / "nodes" / "plant.npz")
    assert (plant["cmd_b_a"] > 1.0 + 1e-9).sum() > 5  # forged 1.2 A applied; the TCU never sends above 1.0


@needs_netns
@pytest.mark.parametrize("profile", ["classic-500k", "fd-secoc"])
def test_lockstep_trace_replays_byte_identical(tmp_path, nominal_lockstep, profile):
    """fd-secoc: given the key, the replayed TCU_ValveCmd frames equal the recorded ones, MACs
    included; without it the replay says it needs it."""
    out, key, _ = nominal_lockstep(profile)
    from hil_scripts.results.replay_report import run_replay
    rep = run_replay(out / "trace.log", tmp_path / "replay", plots=False,
                     secoc_key=key if profile == "fd-secoc" else None)
    assert rep["bus_profile"] == profile and rep["identical"]
    assert rep["valve_cmd_frames_identical"] == rep["valve_cmd_frames_compared"] > 3000
    if profile == "fd-secoc":
        with pytest.raises(ValueError, match="expected the run's key file"):
            run_replay(out / "trace.log", tmp_path / "replay2", plots=False)
        # Another key: the replayed TCU must reject every recorded PLANT_Speeds as a MAC
        # failure, and until the shift starts (commands that do not depend on the speeds:
        # 1st gear, B empty) its frames must equal the recorded ones in payload and freshness
        # and differ in the MAC only. A replay that fed no frames, stepped differently, or
        # ignored the key fails this (a bare "not identical" did not).
        from hil_scripts.trace.reader import read_trace
        from hil_scripts.trace.replay import replay
        from tcu.phases import ControllerKind
        trace = read_trace(out / "trace.log")
        speeds_id = FD.database().get_message_by_name("PLANT_Speeds").frame_id
        n_speeds = sum(1 for m in trace.frames if m.arbitration_id == speeds_id)
        assert rep["received"]["secoc"]["PLANT_Speeds"]["verified"] == n_speeds > 3000  # the run's key
        res = replay(trace, load_calibration(), ControllerKind.parse("ofb-int"), FD.database(),
                     profile=FD, secoc_key=new_key())
        got = res.report()["received"]
        assert got["secoc"]["PLANT_Speeds"]["verified"] == 0
        assert got["secoc"]["PLANT_Speeds"]["mac_errors"] == got["messages"]["PLANT_Speeds"]["secoc_rejected"] \
            == n_speeds
        p = FD.database().get_message_by_name("TCU_ValveCmd").dbc.attributes["SecOCPayloadLength"].value + 1
        b = res.recorded.values["ValveB_Current"]
        before_fill = int(np.flatnonzero(np.nan_to_num(b) > 0)[0])  # slots before the fill command
        pairs = [(x, y) for x, y in zip(res.recorded.payload[1:before_fill], res.replayed.payload[1:before_fill])]
        assert len(pairs) > 2000 and all(x is not None and y is not None for x, y in pairs)
        assert all(x[:p] == y[:p] for x, y in pairs)  # payload (E2E included) and freshness match
        # ... and the 24-bit MACs differ: at most one coincidence (P(>=2) ~ 1e-8 over ~2600 frames)
        assert sum(x[p:] == y[p:] for x, y in pairs) <= 1
