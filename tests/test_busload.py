"""Bus load: worst-case frame length formula and the message set's control-set limit."""
import argparse

import pytest

from dbc import load_database
from dbc.busload import CONTROL_LIMIT, bus_load, control_set, frame_bits
from hil_scripts.commands import busload


def test_frame_bits_known_values():
    # Davis et al. 2007: 8-byte standard frame = 135 bits worst case incl. 3-bit IFS
    assert frame_bits(8) == 135
    assert frame_bits(8, include_ifs=False) == 132   # 8n + 44 + floor((34 + 8n - 1)/4)
    assert frame_bits(0) == 55                        # 47 bits unstuffed + 8 stuff bits
    assert frame_bits(8, extended=True) == 160
    assert [frame_bits(n, include_ifs=False) for n in range(9)] == \
        [8 * n + 44 + (34 + 8 * n - 1) // 4 for n in range(9)]
    with pytest.raises(ValueError, match="expected 0..8 bytes, got 9"):
        frame_bits(9)


def test_control_set_is_1ms_loop_plus_10ms_frames():
    assert set(control_set(load_database())) == {
        "PLANT_Speeds", "TCU_ValveCmd", "PLANT_Powertrain", "DRIVER_Demand", "TCU_Status"}


def test_control_set_under_60_percent_of_500k():
    load = bus_load(load_database())
    assert load.control_load(500_000) < CONTROL_LIMIT
    assert load.control_ok


def test_measured_loads():
    load = bus_load(load_database())
    # 135 + 115 bits per ms + 3 x 135 bits per 10 ms (PLANT_Powertrain, DRIVER_Demand, TCU_Status)
    assert load.control_bits_per_s == pytest.approx(290_500)
    assert load.total_load(1_000_000) == pytest.approx(0.6755)


def run_cli(argv):
    p = argparse.ArgumentParser()
    busload.add_parser(p.add_subparsers())
    args = p.parse_args(["busload", *argv])
    return args.func(args)


def test_cli_prints_table_and_totals(capsys):
    from dbc import DBC_PATH
    assert run_cli(["--dbc", str(DBC_PATH)]) == 0
    out = capsys.readouterr().out
    for name in ("PLANT_Speeds", "TCU_Debug", "control set", "whole set", "@500k", "@1M"):
        assert name in out
    assert "58.1%" in out and "OK" in out


def test_cli_every_profile_within_its_limit(capsys):
    assert run_cli([]) == 0
    out = capsys.readouterr().out
    for text in ("profile classic-1m", "profile classic-500k", "profile fd-secoc", "limit 70% of the bus: OK (65.8%)",
                 "limit 50% of the bus: OK (49.7%)", "2Mbit/s data phase"):
        assert text in out


def test_cli_bad_dbc(tmp_path):
    with pytest.raises(ValueError, match="nope.dbc: expected an existing file"):
        run_cli(["--dbc", str(tmp_path / "nope.dbc")])
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ x\n")
    with pytest.raises(ValueError, match="bad.dbc: not a valid DBC"):
        run_cli(["--dbc", str(bad)])
