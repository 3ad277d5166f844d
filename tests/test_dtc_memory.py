"""The DTC memory's status byte over operation cycles (ISO 14229-1 annex D as documented in
docs/diagnostics.md), and its file: atomic writes that a kill never corrupts."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

from tcu.diag.dtc_memory import CDTC, PDTC, TF, TFSLC, TFTOC, TNCSLC, TNCTOC, DtcMemory, DtcPolicy
from tcu.diag.nvm import NvmWriter, load_memory, write_atomically

P0717 = 0x071700
FF = lambda: {"sim_time": 1.0}  # noqa: E731


def test_new_memory_untested_then_pass_and_fail():
    m = DtcMemory()
    m.start_cycle()
    assert m.status[P0717] == TNCSLC | TNCTOC
    m.report("speeds_timeout", False, FF)
    assert m.status[P0717] == 0
    m.report("speeds_timeout", True, FF)
    assert m.status[P0717] == TF | TFTOC | PDTC | TFSLC  # pending, not yet confirmed
    assert m.snapshot[P0717] == {"sim_time": 1.0}
    m.report("speeds_timeout", True, lambda: {"sim_time": 2.0})
    m.report("speeds_timeout", True, FF)
    assert m.status[P0717] & CDTC  # 3 failed evaluations in the cycle
    assert m.snapshot[P0717] == {"sim_time": 1.0}  # taken at the first failure only
    m.report("speeds_timeout", False, FF)
    assert m.status[P0717] == TFTOC | PDTC | CDTC | TFSLC


def test_confirmed_in_a_second_cycle_pending_dropped_after_a_clean_cycle():
    m = DtcMemory()
    m.start_cycle()
    m.report("speeds_timeout", True, FF)
    m.report("speeds_timeout", False, FF)
    m.start_cycle()
    assert m.status[P0717] == PDTC | TFSLC | TNCTOC
    m.report("speeds_timeout", True, FF)  # failed again in the next cycle: confirmed at once
    assert m.status[P0717] & CDTC
    m2 = DtcMemory()
    m2.start_cycle()
    m2.report("speeds_timeout", True, FF)
    m2.start_cycle()
    m2.report("speeds_timeout", False, FF)  # tested and passed this cycle
    m2.start_cycle()
    assert not m2.status[P0717] & PDTC and m2.status[P0717] & TFSLC


def test_aging_after_clean_cycles():
    m = DtcMemory(policy=DtcPolicy(confirm_evaluations=1, aging_cycles=3))
    m.start_cycle()
    m.report("speeds_timeout", True, FF)
    for i in range(3):
        m.start_cycle()
        assert m.status[P0717] & CDTC, i
        m.report("speeds_timeout", False, FF)
    m.start_cycle()
    assert not m.status[P0717] & CDTC and P0717 not in m.snapshot
    m.start_cycle()  # an untested cycle does not age, and does not reset the count either


def test_dtc_setting_off_and_clear_and_round_trip(tmp_path):
    m = DtcMemory()
    m.start_cycle()
    m.setting_on = False
    m.report("speeds_timeout", True, FF)
    assert m.status[P0717] == TNCSLC | TNCTOC
    m.setting_on = True
    m.report("speeds_timeout", True, FF)
    path = tmp_path / "dtc.json"
    write_atomically(path, m.to_dict())
    m2 = DtcMemory()
    m2.load_dict(load_memory(path))
    assert m2.status == m.status and m2.snapshot == m.snapshot and m2.operation_cycle == 1
    assert m2.clear(P0717) and m2.status[P0717] == TNCSLC | TNCTOC and P0717 not in m2.snapshot
    assert not m2.clear(0x123456)


def test_corrupt_file_warns_and_starts_empty(tmp_path, capsys):
    path = tmp_path / "dtc.json"
    path.write_text('{"format": "tcu-hil dtc mem')
    assert load_memory(path) is None
    assert "expected a JSON record" in capsys.readouterr().err


def test_writer_thread_writes_the_latest(tmp_path):
    path = tmp_path / "dtc.json"
    w = NvmWriter(path)
    for i in range(50):
        w.submit({"i": i})
    w.close({"i": "final"})
    assert json.loads(path.read_text()) == {"i": "final"} and w.errors == 0


def test_a_kill_in_mid_write_never_corrupts_the_file(tmp_path):
    """SIGKILL a process that rewrites the memory as fast as it can, many times: the file is
    always one complete record (the old or the new one), and no temporary is taken for it."""
    path = tmp_path / "dtc.json"
    m = DtcMemory()
    m.start_cycle()
    m.report("speeds_timeout", True, FF)
    write_atomically(path, m.to_dict())
    script = textwrap.dedent(f"""
        import sys
        from tcu.diag.nvm import write_atomically
        from tcu.diag.dtc_memory import DtcMemory
        m = DtcMemory(); m.start_cycle()
        big = {{"sim_time": 1.0, "pad": "x" * 200000}}
        i = 0
        print("go", flush=True)
        while True:
            i += 1
            m.operation_cycle = i
            m.snapshot[0x071700] = big
            write_atomically({str(path)!r}, m.to_dict())
            print(i, flush=True)
    """)
    import random
    rng = random.Random(3)
    for _ in range(12):
        p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, cwd=os.getcwd())
        assert p.stdout.readline().strip() == b"go"
        for _ in range(rng.randint(1, 6)):  # killed somewhere in the next write
            p.stdout.readline()
        p.send_signal(signal.SIGKILL)
        p.wait()
        d = load_memory(path)
        assert d is not None and d["format"] == "tcu-hil dtc memory 1"
        DtcMemory().load_dict(d)
        assert [x.name for x in tmp_path.iterdir()] == ["dtc.json"]  # an interrupted write's temporary: gone
