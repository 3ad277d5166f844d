"""The TCU's XCP slave against pyxcp, unmodified, in-process on python-can's virtual bus
(tests/xcp_rig.py), and its error answers packet by packet: the identification (EPK, the A2L
of GET_ID type 4), seed and key through pyxcp's own cond_unlock, calibration reads of every
characteristic, writes with the calibration's checks (refused ones change nothing), the two
pages, the calibration applied between shifts, BUILD_CHECKSUM, and a 1 ms DAQ list whose
values are the node's outputs of the same tick."""
from __future__ import annotations

import struct
import time
import zlib

import numpy as np
import pytest

from dbc.profiles import get_profile
from hil_scripts.xcp.master import read_entry, write_entry
from hil_scripts.xcp.session import DaqCollector, Session, XcpRefused, _call
from tcu import core
from tcu.calibration import load_calibration
from tcu.xcp import a2l_for
from tcu.xcp.memory_map import CAL_BASE, FILE_BASE, MEAS_BASE
from tcu.xcp.protocol import Err
from tcu.xcp.seed_key import key_for_seed

from .xcp_rig import SlaveRig

CAL = load_calibration()


@pytest.fixture
def rig():
    r = SlaveRig()
    yield r
    r.close()


def cal_value(key):
    sec, name = key.split(".")
    return getattr(getattr(CAL, sec), name)


def test_identification_unlock_and_every_characteristic(rig):
    mmap = rig.node.xcp.slave.map
    with rig.master() as x:
        s = Session(x, mmap)
        c = s.connect()
        assert (c["max_cto"], c["max_dto"], c["epk_matches"]) == (8, 8, True)
        assert s.fetch_a2l() == a2l_for(CAL, get_profile(None))
        assert x.identifier(1) == "tcu_hil_classic_1m"  # what xcp-fetch-a2l names the file
        st = x.getCurrentProtectionStatus()
        assert st["calpag"] and st["daq"]
        assert s.unlock() == {"dbg": False, "pgm": False, "stim": False, "daq": False, "calpag": False}
        for e in mmap.characteristics:  # float32 on the page: within its resolution
            v = cal_value(e.cal_key)
            got = read_entry(x, e)
            want = [float(a) for a in (v if isinstance(v, tuple) else (v,))]
            assert np.allclose(got, want, rtol=1e-6, atol=0), e.name


def test_writes_are_checked_and_applied_between_shifts(rig):
    mmap = rig.node.xcp.slave.map
    k1 = mmap.find("kappa1_per_s")
    with rig.master() as x:
        x.connect()
        with pytest.raises(XcpRefused, match="ACCESS_LOCKED"):  # no UNLOCK yet
            _call(write_entry, x, k1, [5.0])
        x.cond_unlock("calpag")
        before = bytes(rig.node.xcp.slave.pages.working)
        for name, values, why in (("kappa1_per_s", [1e9], "envelope"), ("kappa1_per_s", [float("nan")], "NaN"),
                                  ("clutch_b.mu_slip_rad_s", [0.0, 50.0, 10.0, 200.0, 300.0, 400.0], "increasing"),
                                  ("predict_bus_delay", [7], "bool")):
            with pytest.raises(XcpRefused, match="OUT_OF_RANGE"):
                _call(write_entry, x, mmap.find(name), values)
            assert bytes(rig.node.xcp.slave.pages.working) == before, why  # nothing changed
        x.setMta(MEAS_BASE)
        with pytest.raises(XcpRefused, match="WRITE_PROTECTED"):  # a measurement
            _call(x.download, b"\0\0")
        x.setMta(0x0900_0000)
        with pytest.raises(XcpRefused, match="ACCESS_DENIED"):  # outside the map
            _call(x.download, b"\0\0")
        write_entry(x, k1, [5.0])
        assert read_entry(x, k1) == [5.0]
        mu = mmap.find("clutch_b.mu")  # a CURVE: one element changed, the rest kept
        write_entry(x, mu, [0.11, 0.117, 0.125, 0.131, 0.136, 0.14])
        x.setCalPage(0x02, 0, 0)  # the master looks at the reference page: unchanged, write-protected
        assert read_entry(x, k1) == pytest.approx([CAL.slip_controller.kappa1_per_s], rel=1e-6)
        with pytest.raises(XcpRefused, match="WRITE_PROTECTED"):
            _call(write_entry, x, k1, [6.0])
        assert (x.getCalPage(0x01, 0), x.getCalPage(0x02, 0)) == (1, 0)
    # the TCU takes the working page while idle (between shifts), from a step after the write
    assert rig.node.cal.slip_controller.kappa1_per_s == CAL.slip_controller.kappa1_per_s
    rig.step(3)
    assert rig.node.cal.slip_controller.kappa1_per_s == 5.0
    assert rig.node.calibration_changes[-1]["source"] == "xcp"
    # every other key kept exactly (float32 pages: unchanged elements are not re-read)
    assert rig.node.cal.clutch_b.mu == (0.11, 0.117, 0.125, 0.131, 0.136, 0.14)
    assert rig.node.cal.clutch_b.mu[0] == CAL.clutch_b.mu[0]  # exactly: not re-read from float32
    assert rig.node.cal.replace(slip_controller={"kappa1_per_s": CAL.slip_controller.kappa1_per_s},
                                clutch_b={"mu": list(CAL.clutch_b.mu)}) == CAL
    # ... and what the compiled logic reads: the constant, and the curve as its lookup table
    # (the tables once stayed at the power-on calibration's: a written curve did nothing)
    a = rig.node.logic.arrays
    assert a.c[0]["k1"] == 5.0
    assert tuple(a.ty[0, core.T_MU, :a.tn[0, core.T_MU]]) == (0.11, 0.117, 0.125, 0.131, 0.136, 0.14)
    slip = CAL.clutch_b.mu_slip_rad_s
    assert core.lookup(a.tx, a.ty, a.tn, 0, core.T_MU, 0.5 * (slip[2] + slip[3])) == pytest.approx(0.128)


def test_reference_page_undoes_and_checksum(rig):
    mmap = rig.node.xcp.slave.map
    with rig.master() as x:
        x.connect()
        x.cond_unlock("calpag")
        write_entry(x, mmap.find("kappa1_per_s"), [5.0])
        rig.step(3)
        assert rig.node.cal.slip_controller.kappa1_per_s == 5.0
        x.setCalPage(0x83, 0, 0)  # ECU and master on the reference page
        rig.step(3)
        assert rig.node.cal.slip_controller.kappa1_per_s == CAL.slip_controller.kappa1_per_s
        x.setMta(CAL_BASE)
        data = x.fetch(mmap.cal_size)
        x.setMta(CAL_BASE)
        r = x.buildChecksum(mmap.cal_size)
        assert r.checksum == zlib.crc32(data) and data == rig.node.xcp.slave.pages.reference


def test_daq_1ms_values_are_the_ticks_outputs(rig):
    mmap = rig.node.xcp.slave.map
    names = ["slip_ref_rad_s", "slip_error_rad_s", "pressure_b_est_kpa", "pressure_b_des_kpa", "integral_state",
             "valve_b_current_a", "valve_a_current_a", "shift_phase", "tick"]
    policy = DaqCollector([])
    with rig.master(policy=policy) as x:
        s = Session(x, mmap, policy)
        x.connect()
        x.cond_unlock("daq")
        s.daq_start(names)
        k0 = rig.k
        rig.step(500)
        deadline = time.monotonic() + 20  # the master's listener takes them as they come
        while len(policy.samples) < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        d = s.daq_stop()
    ticks = [int(t) for t in d["raw"]["tick"]]
    assert ticks == list(range(k0, k0 + 500))  # every event, in order, none lost
    assert d["timestamps_s"] == pytest.approx([i * 1e-3 for i in range(500)], abs=1e-9)
    log = rig.node.log
    logged_tick = np.round(log.column("t_s") / 1e-3).astype(int)
    for n in names[:7]:
        logged = dict(zip(logged_tick, log.column(n)))
        e = mmap.by_name[n]
        for k, v in zip(ticks, d["values"][n]):
            assert abs(v - logged[k]) <= e.factor / 2 + 1e-9, (n, k, v, logged[k])
    phase = dict(zip(logged_tick, log.column("phase")))
    assert [phase[k] for k in ticks] == d["values"]["shift_phase"]
    assert rig.node.report()["xcp"]["daq_lists"][0]["samples"] == 500


# --- packet by packet --------------------------------------------------------------------------
def slave_of(rig):
    return rig.node.xcp.slave


def ask(slave, *cto, now=0.0):
    return slave.handle(bytes(cto), now)


def test_error_answers():
    from tcu.xcp import make_slave
    sources = {"out": np.zeros(14), "inp": np.zeros(9), "theta": np.ones(1), "tick": np.zeros(1, np.int64)}
    s = make_slave(CAL, get_profile(None), sources)
    assert ask(s, 0xFD) == []  # not connected: silent but for CONNECT
    assert ask(s, 0xFF, 0x00)[0][:2] == b"\xff\x05"
    assert ask(s, 0xFC) == [bytes((0xFE, Err.CMD_SYNCH))]
    assert ask(s, 0xC0, 0x00) == [bytes((0xFE, Err.CMD_UNKNOWN))]  # GET_VERSION (level 1): not ours
    assert ask(s, 0xF6, 0, 0) == [bytes((0xFE, Err.CMD_SYNTAX))]  # SET_MTA without its address
    assert ask(s, 0xF4, 4, 0, 0, *struct.pack("<I", 0x0900_0000)) == [bytes((0xFE, Err.ACCESS_DENIED))]
    assert ask(s, 0xF0, 1, 0) == [bytes((0xFE, Err.ACCESS_LOCKED))]  # DOWNLOAD before UNLOCK
    assert ask(s, 0xD5, 0, 1, 0) == [bytes((0xFE, Err.ACCESS_LOCKED))]  # ALLOC_DAQ before UNLOCK
    seed = ask(s, 0xF8, 0, 0x04)[0]
    assert seed[:2] == b"\xff\x04"
    assert ask(s, 0xF7, 4, 0, 0, 0, 0) == [bytes((0xFE, Err.ACCESS_LOCKED))]  # wrong key ...
    assert ask(s, 0xFD) == []  # ... ends the session
    ask(s, 0xFF, 0)
    seed = ask(s, 0xF8, 0, 0x04)[0][2:6]
    assert ask(s, 0xF7, 4, *key_for_seed(0x04, seed)) == [b"\xff\x01"]  # DAQ unlocked, CAL/PAG still locked
    assert ask(s, 0xD4, 0, 0, 0, 1) == [bytes((0xFE, Err.SEQUENCE))]  # ALLOC_ODT before ALLOC_DAQ
    assert ask(s, 0xD6) == [b"\xff"]
    assert ask(s, 0xD5, 0, 1, 0) == [b"\xff"]
    assert ask(s, 0xDE, 1, 0, 0) == [bytes((0xFE, Err.DAQ_CONFIG))]  # start a list with no ODT
    assert ask(s, 0xD4, 0, 0, 0, 1) == [b"\xff"]
    assert ask(s, 0xD3, 0, 0, 0, 0, 1) == [b"\xff"]
    assert ask(s, 0xE2, 0, 0, 0, 0, 0) == [b"\xff"]
    assert ask(s, 0xE1, 0xFF, 2, 0, *struct.pack("<I", CAL_BASE)) == [bytes((0xFE, Err.ACCESS_DENIED))]
    assert ask(s, 0xE1, 0xFF, 2, 0, *struct.pack("<I", MEAS_BASE)) == [b"\xff"]
    assert ask(s, 0xE0, 0x10, 0, 0, 5, 0, 1, 0) == [bytes((0xFE, Err.OUT_OF_RANGE))]  # event 5: none
    assert ask(s, 0xE0, 0x10, 0, 0, 0, 0, 1, 0) == [b"\xff"]
    assert ask(s, 0xDE, 1, 0, 0) == [b"\xff\x00"]  # started, first PID 0
    s.daq.sample(7)
    assert not s.daq.queue and s.daq.pack() and not s.daq.pack()  # sampled in the tick, packed in idle time
    assert list(s.daq.queue) == [b"\x00" + (7000).to_bytes(4, "little") + b"\x00\x00"]
    assert ask(s, 0xD5, 0, 1, 0) == [bytes((0xFE, Err.DAQ_ACTIVE))]
    assert ask(s, 0xF5, 200) == [bytes((0xFE, Err.ACCESS_DENIED))]  # the MTA at 0: nothing there
    assert ask(s, 0xF6, 0, 0, 0, *struct.pack("<I", FILE_BASE)) == [b"\xff"]
    up = ask(s, 0xF5, 200)  # slave block mode: 29 packets of up to 7 bytes, each with the PID
    assert len(up) == 29 and all(p[0] == 0xFF for p in up) and b"".join(p[1:] for p in up) == s.blocks["file"][1][:200]
