"""End to end: `hil_scripts/tools/vcan-vm -- COMMAND` on a real SocketCAN vcan0 in a QEMU guest.

The machine's kernel has no SocketCAN; vcan-vm boots Debian's stock
kernel under TCG with the host's root shared read-only, so the host's Python, venv and
can-utils run in the guest. Skipped with the reason where qemu, busybox-static or the kernel
package cannot be had (.ci/run installs them; this test never runs apt-get: it forbids
vcan-vm to download the kernel and uses only what is cached).

Boot time and run times are printed (run pytest with -s to see them).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from .test_diag_run import KAPPA1_WRITTEN, exchange_script

ROOT = Path(__file__).resolve().parents[1]
VCAN_VM = ROOT / "hil_scripts" / "tools" / "vcan-vm"
PY = Path(sys.executable)

# The guest emulates its CPU (TCG): Python runs 30-60x slower there, and these three tests take
# about 15 minutes of one core. They are the third phase of .ci/run (`pytest -m vm`), after the
# README's test command, which leaves them out to stay within its 10 minutes.
pytestmark = [pytest.mark.vm, pytest.mark.skipif(sys.platform != "linux", reason="vcan-vm needs Linux")]


def _run_vm(args, *, cwd=ROOT, timeout=600, env=None):
    e = dict(os.environ)
    e["VCAN_VM_NO_DOWNLOAD"] = "1"
    if env:
        e.update(env)
    t0 = time.monotonic()
    proc = subprocess.run(
        [str(VCAN_VM), *args],
        cwd=cwd,
        env=e,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    wall = time.monotonic() - t0
    m = re.search(r"vcan-vm: boot ([\d.]+) s .*COMMAND ([\d.]+) s, total ([\d.]+) s", proc.stderr)
    times = (
        {"boot_s": float(m[1]), "command_s": float(m[2]), "total_s": float(m[3])}
        if m
        else {"total_s": wall}
    )
    return proc, times


@pytest.fixture(scope="module")
def vm_ready():
    if shutil.which("qemu-system-x86_64") is None:
        pytest.skip("qemu-system-x86_64 not installed (apt-get install -y qemu-system-x86)")
    proc, _ = _run_vm(["--prepare"], timeout=300)
    if proc.returncode == 77:
        pytest.skip(proc.stderr.strip().splitlines()[-1])
    assert proc.returncode == 0, proc.stderr


def _need_candump():
    if shutil.which("candump") is None or shutil.which("cansend") is None:
        pytest.skip("can-utils not installed (apt-get install -y can-utils)")


def _frames(path: Path) -> list[tuple[int, str]]:
    """(arbitration id, payload hex) of every frame of a candump -L log, in order."""
    out = []
    for line in path.read_text().splitlines():
        m = re.match(r"\(\s*[\d.]+\)\s+\S+\s+([0-9A-Fa-f]+)#(\S*)", line)
        if m:
            p = m[2].split()[0].upper() if m[2] else ""
            if p.startswith("#") and len(p) > 1:
                # CAN FD: "##<flags><data>"; candump sets CANFD_FDF (0x4) in the flags, which
                # python-can's writer leaves out: compare BRS and ESI only
                p = f"#{int(p[1], 16) & ~0x4:X}{p[2:]}"
            out.append((int(m[1], 16), p))
    return out


ROUND_TRIP = textwrap.dedent(
    """
    import json, statistics, sys, time
    import can
    a = can.Bus(interface="socketcan", channel="vcan0")
    b = can.Bus(interface="socketcan", channel="vcan0")
    rtt = []
    for i in range(50):
        t0 = time.perf_counter()
        a.send(can.Message(arbitration_id=0x100 + i, data=bytes([i, 0xAA]), is_extended_id=False))
        m = b.recv(2.0)
        assert m is not None and m.arbitration_id == 0x100 + i and m.data == bytes([i, 0xAA]), m
        b.send(can.Message(arbitration_id=0x200 + i, data=bytes([i]), is_extended_id=False))
        r = a.recv(2.0)
        assert r is not None and r.arbitration_id == 0x200 + i, r
        rtt.append(time.perf_counter() - t0)
    a.shutdown(); b.shutdown()
    json.dump({"n": len(rtt), "p50_ms": 1e3 * statistics.median(rtt),
               "max_ms": 1e3 * max(rtt)}, open(sys.argv[1], "w"))
    """
)


def guest_run_script(path: Path, run_args: str, *, before: str = "", after: str = "") -> Path:
    """A guest script (bash) around one lockstep `tcu-hil run` on the guest's vcan0, writing
    to $VCAN_VM_RESULTS/run; ``before``/``after``: shell lines around the run (a capture).
    It exits with the run's code and writes the guest's warm-up and run times to times.json."""
    lines = [
        'R="$VCAN_VM_RESULTS"',
        "# Python starts ~30-60x slower under TCG: ask tcu-hil run for a long readiness wait",
        "export TCU_HIL_READY_TIMEOUT=600",
        "up() { cut -d' ' -f1 /proc/uptime; }",
        "t0=$(up)",
        "# warm the page cache and the imports (cold 9p reads under TCG are slow); the",
        "# compiled cores load from the cache vcan-vm filled on the host (NUMBA_CPU_NAME)",
        f"{PY} -m hil_scripts.sim.warm",
        "t1=$(up)",
        *before.splitlines(),
        f'{PY.parent / "tcu-hil"} run --interface socketcan --channel vcan0 --mode lockstep --no-plots '
        f'--out "$R/run" {run_args}',
        "rc=$?",
        "t2=$(up)",
        *after.splitlines(),
        'echo "{\\"warm_s\\": $(awk -v a=$t0 -v b=$t1 \'BEGIN{print b-a}\'), '
        '\\"run_s\\": $(awk -v a=$t1 -v b=$t2 \'BEGIN{print b-a}\')}" > "$R/times.json"',
        "exit $rc",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_vcan_vm_socketcan_round_trip_candump_and_exit_code(vm_ready, tmp_path):
    """One boot: vcan0 exists, python-can round trips on it, can-utils' candump records
    frames sent by cansend and by python-can, and COMMAND's exit code (3) comes back."""
    _need_candump()
    res = tmp_path / "res"
    (tmp_path / "rt.py").write_text(ROUND_TRIP)
    script = tmp_path / "guest.sh"
    script.write_text(
        textwrap.dedent(
            f"""\
            set -e
            R="$VCAN_VM_RESULTS"
            ip -details link show vcan0 > "$R/link.txt"
            candump -L vcan0 > "$R/candump.log" &
            CD=$!
            sleep 0.3
            cansend vcan0 123#DEADBEEF
            cansend vcan0 7FF#
            {PY} {tmp_path / 'rt.py'} "$R/rt.json"
            cansend vcan0 0A0#0102030405060708
            sleep 0.3
            kill $CD
            wait $CD || true
            echo guest-stdout-ok
            echo guest-stderr-ok >&2
            exit 3
            """
        )
    )
    proc, times = _run_vm(["--results", str(res), "--", "bash", str(script)], cwd=tmp_path)
    print(f"\nvcan-vm basic: {times}", proc.stderr.splitlines()[-1])
    assert proc.returncode == 3, proc.stderr[-3000:]
    assert "guest-stdout-ok" in proc.stdout
    assert "guest-stderr-ok" in proc.stderr
    link = (res / "link.txt").read_text()
    assert "vcan0" in link and "vcan" in link.split("link/can", 1)[-1], link
    assert "UP" in link
    rt = json.loads((res / "rt.json").read_text())
    print(f"python-can round trip on vcan0 in the guest: {rt}")
    assert rt["n"] == 50
    frames = _frames(res / "candump.log")
    expected = [(0x123, "DEADBEEF"), (0x7FF, "")]
    for i in range(50):
        expected += [(0x100 + i, f"{i:02X}AA"), (0x200 + i, f"{i:02X}")]
    expected += [(0x0A0, "0102030405060708")]
    assert frames == expected



# A short drive-away so that the run fits in a few minutes of TCG: the nominal scenario with
# a light vehicle (the 1->2 shift comes at ~1.2 s instead of ~2.6 s) and 2 plant sub-steps.
FAST_SCENARIO = {"vehicle.mass_kg": 500.0, "integration.substeps": 2, "driver.launch_delay_s": 0.0}


# ... and an upshift line at 15 km/h instead of 40 (at 90 % throttle): the shift starts at
# 0.33 s and is done at 1.08 s (offline), half the simulated time and of the TCG minutes.
FAST_UPSHIFT = ("upshift_speed_kmh = [15.0, 18.0, 28.0, 40.0, 42.0]", "upshift_speed_kmh = [8.0, 9.0, 12.0, 15.0, 16.0]")


# the downshift line below the fast upshift line by the schedule's hysteresis (4 km/h) and more
FAST_DOWNSHIFT = ("downshift_speed_kmh = [8.0, 11.0, 18.0, 28.0, 30.0]",
                  "downshift_speed_kmh = [2.0, 3.0, 5.0, 8.0, 9.0]")


def _fast_calibration(path: Path) -> Path:
    """The shipped calibration with the fast upshift line, and beside it (``fast_schedule``)
    the shipped shift schedule with a downshift line that fits it: pass both to the TCU."""
    text = (ROOT / "tcu" / "calibration" / "default.toml").read_text()
    assert FAST_UPSHIFT[0] in text, "the shipped shift map changed: update FAST_UPSHIFT"
    path.write_text(text.replace(*FAST_UPSHIFT))
    sched = (ROOT / "tcu" / "calibration" / "shift_schedule.toml").read_text()
    assert FAST_DOWNSHIFT[0] in sched, "the shipped downshift line changed: update FAST_DOWNSHIFT"
    fast_schedule(path).write_text(sched.replace(*FAST_DOWNSHIFT))
    return path


def fast_schedule(cal: Path) -> Path:
    return cal.with_name(cal.stem + "_schedule.toml")


def _fast_scenario(path: Path) -> Path:
    text = (ROOT / "plant_emulator" / "scenarios" / "nominal.toml").read_text()
    text = re.sub(r'(?m)^name = .*$', 'name = "vcan-vm-fast"', text)
    for key, value in FAST_SCENARIO.items():
        text = re.sub(rf"(?m)^{key.split('.')[1]} = .*$", f"{key.split('.')[1]} = {value}", text)
    path.write_text(text)
    return path


def test_tcu_hil_run_on_vcan0_in_guest_candump_equals_trace(vm_ready, tmp_path):
    """The check (review figures use SimTime, so candump's wall-clock timestamps do not
    matter for the shift figures): in the guest, on its FD-capable vcan0 (MTU 72), `tcu-hil
    run --interface socketcan --channel vcan0 --mode lockstep --bus-profile fd-secoc`
    completes while can-utils' candump -L records the same run beside the project's
    recorder; candump's frames == trace.log's frames (CAN FD, MACs included), log2asc
    converts the capture, and (with `tcu-hil review --secoc-key`) both traces review to the
    same figures with every MAC verified. The same run carries the diagnostic exchange
    (classic frames on the FD bus; one boot for both: TCG minutes): see check_diagnostics."""
    _need_candump()
    res = tmp_path / "res"
    scen = tmp_path / "fast.toml"
    scen.write_text(re.sub(r"(?m)^launch_delay_s = .*$", "launch_delay_s = 1.0",
                           _fast_scenario(tmp_path / "fast0.toml").read_text()))
    cal = _fast_calibration(tmp_path / "fast_cal.toml")
    diag = tmp_path / "diag.txt"
    diag.write_text(DIAG_SCRIPT)
    from dbc.secoc import new_key, write_key
    key = write_key(tmp_path / "secoc.key", new_key())
    script = guest_run_script(
        tmp_path / "guest.sh",
        f"--scenario {scen} --calibration {cal} --shift-schedule {fast_schedule(cal)} --after-shift 0.05 "
        f"--fault stop:PLANT_Speeds@0.1s+30ms --diag {diag} --bus-profile fd-secoc --secoc-key {key}",
        before='candump -L vcan0 > "$R/candump.log" &\nCD=$!\nsleep 0.5',
        after='sleep 0.5\nkill $CD\nlog2asc -I "$R/candump.log" -O "$R/candump.asc" vcan0')
    proc, times = _run_vm(["--results", str(res), "--", "bash", str(script)], cwd=ROOT, timeout=900)
    guest_times = json.loads((res / "times.json").read_text()) if (res / "times.json").exists() else {}
    print(f"\nvcan-vm tcu-hil run: {times} in guest {guest_times}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    summary = json.loads((res / "run" / "summary.json").read_text())
    assert summary["mode"] == "lockstep"
    assert summary["shifts"] and summary["shifts"][0]["shift_completed"]
    ours = _frames(res / "run" / "trace.log")
    theirs = _frames(res / "candump.log")
    print(f"frames: trace.log {len(ours)}, candump {len(theirs)}")
    assert len(ours) > 1000
    # The lockstep nodes take turns, so their frames reach every socket in one order; the
    # tester sends whenever it likes, and where one of its frames meets a node's frame, two
    # receiving sockets may see the pair either way round. So: the nodes' frames, in order,
    # and (check_diagnostics) the diagnostic channel's, in order; nothing more, nothing less.
    diag_ids = {0x7DF, 0x7E1, 0x7E9}
    assert len(theirs) == len(ours)
    assert [f for f in theirs if f[0] not in diag_ids] == [f for f in ours if f[0] not in diag_ids]
    assert sum(p.startswith("#") for _, p in ours) > 1000  # CAN FD frames (candump's "##")
    # every MAC verified at the nodes (the stopped speeds cost one E2E counter jump, as in classic)
    assert sum(r.get("secoc_rejected", 0) for n, r in summary["frames"].items() if not n.startswith("_")) == 0
    # log2asc converted the capture: python-can reads every frame of it back, FD ones as FD
    import can
    asc = list(can.ASCReader(str(res / "candump.asc")))
    assert len(asc) == len(theirs) and sum(m.is_fd for m in asc) == sum(p.startswith("#") for _, p in theirs)

    figures = {}
    for name, trace in (("trace", res / "run" / "trace.log"), ("candump", res / "candump.log")):
        out = tmp_path / f"review-{name}"
        r = subprocess.run([str(PY.parent / "tcu-hil"), "review", str(trace), "--out", str(out), "--no-plots",
                            "--secoc-key", str(key)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        figures[name] = json.loads((out / "summary.json").read_text())
        sec = figures[name]["secoc"]
        assert figures[name]["bus_profile"] == "fd-secoc" and sec["verified"]
        assert all(c["mac_errors"] == c["stale"] == 0 and c["verified"] > 0 for c in sec["by_message"].values())
    a, b = figures["trace"], figures["candump"]
    assert len(a["shifts"]) == len(b["shifts"]) >= 1
    for sa, sb in zip(a["shifts"], b["shifts"]):
        for key, va in sa.items():
            if isinstance(va, (int, float)) and not isinstance(va, bool):
                # the tolerances: tracking error 0.1 rad/s, durations 2 ms
                tol = 0.1 if key.endswith("rad_s") else 2e-3 if key.endswith("_s") else 1e-3 * abs(va)
                assert sb[key] == pytest.approx(va, abs=max(tol, 1e-9)), key
            else:
                assert sb[key] == va, key
    check_diagnostics(summary, res, scen, cal, figures)


# The diagnostic exchange of the guest's run: a stop of PLANT_Speeds early on, then the tester
# reads the DTC, clears, is refused a write before unlocking, writes kappa1 and reads it back,
# all before the shift, which a launch 1 s later puts at ~1.3 s of simulated time.
DIAG_SCRIPT = exchange_script(0.3)


def check_diagnostics(s, res, scen, cal, reviews):
    """The diagnostic exchange of the guest's run (udsoncan's Client over can-isotp on the
    guest's SocketCAN vcan0, as on a bench): the tester found the DTC of the stopped
    PLANT_Speeds with its freeze frame, cleared it, was refused a locked write, wrote a gain,
    and the shift ran on it (lockstep: the offline figure with that gain, within 0.1 rad/s).
    candump's capture holds the same diagnostic frames and reviews to the same exchanges."""
    from hil_scripts.sim.closed_loop import simulate
    from hil_scripts.results.metrics import summarize
    from plant_emulator import load_scenario
    from tcu.calibration import load_calibration

    r = {x["line"]: x for x in s["diag_script"]}
    assert sorted(r) == [1, 2, 3, 4, 5, 6, 7], r
    p0717 = {d["code"]: d for d in r[2]["dtcs"]}["P0717"]
    assert "testFailedSinceLastClear" in p0717["status_bits"]
    assert 0.10 <= p0717["snapshot"]["sim_time"] <= 0.12
    assert r[3]["ok"] and r[4]["dtcs"] == []
    assert not r[5]["ok"] and r[5]["nrc"] == 0x33
    assert r[6]["ok"] and r[7]["values"]["kappa1"] == KAPPA1_WRITTEN
    w = s["diagnostics"]["calibration_writes"][0]
    assert w["applied_s"] < s["shifts"][0]["shift_start_s"], (w, s["shifts"][0]["shift_start_s"])
    base = load_calibration(cal)
    # the RMS tracking error shows the gain on this short shift (the max error hardly moves)
    ref = summarize(simulate(load_scenario(scen), base.replace(slip_controller={"kappa1_per_s": KAPPA1_WRITTEN}),
                             "ofb-int"))["rms_slip_error_rad_s"]
    ref_default = summarize(simulate(load_scenario(scen), base, "ofb-int"))["rms_slip_error_rad_s"]
    print(f"RMS slip error {s['rms_slip_error_rad_s']:.3f} rad/s; offline kappa1 {KAPPA1_WRITTEN:g}: {ref:.3f}, "
          f"default: {ref_default:.3f}")
    assert s["rms_slip_error_rad_s"] == pytest.approx(ref, abs=0.1)
    assert abs(ref - ref_default) > 0.5
    # candump saw the same diagnostic frames, and its capture reviews to the same exchanges
    diag_ids = {0x7DF, 0x7E1, 0x7E9}
    ours = [f for f in _frames(res / "run" / "trace.log") if f[0] in diag_ids]
    theirs = [f for f in _frames(res / "candump.log") if f[0] in diag_ids]
    assert ours and theirs == ours
    ra, rb = reviews["trace"], reviews["candump"]
    key = lambda e: (e["service"], e["detail"], e["outcome"])  # noqa: E731
    assert [key(e) for e in ra["diagnostic_exchanges"]] == [key(e) for e in rb["diagnostic_exchanges"]]
    assert any(e["outcome"] == "NRC 0x33 SecurityAccessDenied" for e in rb["diagnostic_exchanges"])


def test_xcp_on_vcan0_in_guest_pyxcp_over_socketcan(vm_ready, tmp_path):
    """Issue 22's exchange on the guest's real vcan0: `tcu-hil run --interface socketcan
    --channel vcan0 --mode lockstep --bus-profile classic-1m --xcp SCRIPT`, the master pyxcp,
    unmodified, over SocketCAN (its CAN transport on the python-can socketcan bus). The script
    of tests/test_xcp_run.py: connect (EPK checked), unlock, read kappa1 (= the calibration),
    write it on the working page (a wild value refused with ERR_OUT_OF_RANGE), a DAQ list of
    8 signals on the 1 ms event over the whole shift into an MF4, fetch the A2L over GET_ID
    type 4 (= `tcu-hil a2l`'s), the reference page (applied after the shift), kappa1 read back,
    disconnect. Checked with that test's misses_of: no DTO lost (the master's samples = the
    TCU's = its steps while the list ran), every DAQ value = TCU_Debug of the same tick within
    the A2L's and the DBC's resolution, and the shift ran on the written gain (lockstep: the
    offline RMS error with it, within 0.1 rad/s; the max error of this short shift hardly
    moves). The guest's times are printed (pytest -s)."""
    from hil_scripts.results.metrics import summarize
    from hil_scripts.sim.closed_loop import simulate
    from plant_emulator import load_scenario
    from tcu.calibration import load_calibration

    from .test_xcp_run import KAPPA1, SIGNALS, misses_of, script

    res = tmp_path / "res"
    scen = tmp_path / "fast.toml"
    # the shift at ~1.3 s: the master connects, unlocks, writes and starts its list before it
    scen.write_text(re.sub(r"(?m)^launch_delay_s = .*$", "launch_delay_s = 1.0",
                           _fast_scenario(tmp_path / "fast0.toml").read_text()))
    cal = _fast_calibration(tmp_path / "fast_cal.toml")
    base = load_calibration(cal)
    ref_new, ref_default = (summarize(simulate(load_scenario(scen), c, "ofb-int"))["rms_slip_error_rad_s"]
                            for c in (base.replace(slip_controller={"kappa1_per_s": KAPPA1}), base))
    assert abs(ref_new - ref_default) > 0.5  # the written gain is one this shift shows
    xcp = tmp_path / "xcp.txt"
    # the list runs to 0.15 s after the shift (~2.05 s); the A2L's fetch and the reference page
    # after it take ~0.7 s of the TCU's clock (on the host too): the run goes on 2 s
    xcp.write_text(script(SIGNALS, stop_s=2.2))
    guest = guest_run_script(tmp_path / "guest.sh", f"--scenario {scen} --calibration {cal} "
                             f"--shift-schedule {fast_schedule(cal)} --after-shift 2 "
                             f"--bus-profile classic-1m --xcp {xcp}")
    proc, times = _run_vm(["--results", str(res), "--", "bash", str(guest)], cwd=ROOT, timeout=1500)
    out = res / "run"
    guest_times = json.loads((res / "times.json").read_text()) if (res / "times.json").exists() else {}
    print(f"\nvcan-vm tcu-hil run --xcp: {times} in guest {guest_times}")
    assert (out / "summary.json").exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    s["_returncode"] = proc.returncode
    lines = {r["line"]: r for r in s.get("xcp_script", [])}
    if lines:
        t_first = min(r["wall_s"] for r in lines.values())
        print("xcp lines (guest wall s from the first):",
              {n: (r["command"].split(" --")[0][:24], round(r["wall_s"] - t_first, 1), r["ok"]) for n, r in lines.items()})
    print(f"TCU: {s['loop']['ticks']} steps, {s['loop']['realtime_factor']} simulated s per wall s; "
          f"RMS slip error {s.get('rms_slip_error_rad_s')} rad/s, offline with kappa1 {KAPPA1:g}: {ref_new:.3f}, "
          f"default: {ref_default:.3f}; xcp {json.dumps({k: v for k, v in (s.get('xcp') or {}).items() if k != 'calibration_writes'})[:600]}")
    assert s["mode"] == "lockstep"
    assert "interface=socketcan channel=vcan0" in (out / "nodes" / "tcu.log").read_text()
    why = misses_of(out, s, "classic-1m", ref_new, SIGNALS, metric="rms_slip_error_rad_s", tol=0.1)
    assert not why, why
