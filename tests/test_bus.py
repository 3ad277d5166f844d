"""Bus opening: choice order, udp_multicast rules, errors, own-frame filtering.

Only the netns test really sends, and only inside a private network namespace.
"""
import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

import dbc.bus as bus_mod
from dbc import load_database
from dbc.bus import (BusError, UdpGroup, add_bus_arguments, choose_udp_group, open_bus, own_ids,
                     receive_filters, udp_env)
from dbc.netns import netns_command, netns_unavailable_reason

ROOT = Path(__file__).resolve().parents[1]


class FakeBus:
    def __init__(self, **kwargs):
        self.kwargs = kwargs


@pytest.fixture
def fake(monkeypatch, tmp_path):
    """can.Bus recorded, no python-can config, no vcan0, no CAN_HIL env."""
    monkeypatch.setattr(bus_mod.can, "Bus", FakeBus)
    monkeypatch.setattr(bus_mod, "VCAN0", tmp_path / "no-vcan0")
    monkeypatch.setattr(bus_mod, "_python_can_config", lambda: None)
    for var in ("CAN_HIL_UDP_GROUP", "CAN_HIL_UDP_PORT"):
        monkeypatch.delenv(var, raising=False)
    return monkeypatch


def parse(argv):
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    return p.parse_args(argv)


def test_arguments_defaults():
    args = parse([])
    assert (args.interface, args.channel, args.bitrate, args.udp_hop_limit, args.udp_port) == \
        (None, None, None, 0, None)


def test_command_line_passed_as_named(fake):
    bus, desc = open_bus(parse(["--interface", "pcan", "--channel", "PCAN_USBBUS1",
                                "--bitrate", "500000"]))
    assert bus.kwargs == {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500000}
    assert "interface=pcan channel=PCAN_USBBUS1" in desc and "command line" in desc


def test_command_line_udp_gets_hop_limit_zero_and_classic(fake):
    bus, desc = open_bus(parse(["--interface", "udp_multicast", "--channel", "239.1.2.3",
                                "--udp-port", "40001"]))
    assert bus.kwargs == {"interface": "udp_multicast", "channel": "239.1.2.3", "port": 40001,
                          "hop_limit": 0, "fd": False}
    assert "hop_limit=0" in desc


def test_node_filters_where_the_bus_filters_in_the_kernel(fake):
    """SocketCAN (and hardware) filter before the frame reaches Python: the node's filter holds
    just what it receives. python-can filters udp_multicast in Python after unpacking: no
    python-can filter there (a socket filter instead: the netns test above)."""
    bus, _ = open_bus(parse(["--interface", "socketcan", "--channel", "vcan0"]), node="TCU",
                      receives=("PLANT_Speeds", "PLANT_Time"))
    ids = {f["can_id"] for f in bus.kwargs["can_filters"]}
    db = load_database()
    assert ids == {db.get_message_by_name(n).frame_id for n in ("PLANT_Speeds", "PLANT_Time")}
    bus, _ = open_bus(parse(["--interface", "udp_multicast", "--channel", "239.1.2.3"]), node="TCU",
                      receives=("PLANT_Speeds",))
    assert "can_filters" not in bus.kwargs
    with pytest.raises(ValueError, match="'PLANT_Nope' is not a message"):
        open_bus(parse(["--interface", "socketcan", "--channel", "vcan0"]), node="TCU", receives=("PLANT_Nope",))


def test_python_can_config_used_and_udp_hop_limit_forced(fake):
    fake.setattr(bus_mod, "_python_can_config",
                 lambda: {"interface": "udp_multicast", "channel": "239.9.9.9", "hop_limit": 5})
    bus, desc = open_bus({})
    assert bus.kwargs["channel"] == "239.9.9.9" and bus.kwargs["hop_limit"] == 0
    assert "python-can config" in desc


def test_real_python_can_env_config(monkeypatch):
    monkeypatch.setattr(bus_mod.can, "Bus", FakeBus)
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "hil")
    bus, desc = open_bus(None)
    assert bus.kwargs["interface"] == "virtual" and bus.kwargs["channel"] == "hil"
    monkeypatch.setenv("CAN_INTERFACE", "bogus")
    with pytest.raises(BusError, match="bogus"):
        open_bus(None)


def test_vcan0_when_present(fake, tmp_path):
    (tmp_path / "vcan0").mkdir()
    fake.setattr(bus_mod, "VCAN0", tmp_path / "vcan0")
    bus, desc = open_bus({})
    assert bus.kwargs == {"interface": "socketcan", "channel": "vcan0"}
    assert "vcan0 present" in desc


def test_udp_fallback_group_order(fake):
    bus, _ = open_bus({}, default_group=UdpGroup("239.4.5.6", 41000))
    assert bus.kwargs == {"interface": "udp_multicast", "channel": "239.4.5.6", "port": 41000,
                          "hop_limit": 0, "fd": False}
    for k, v in udp_env(UdpGroup("239.7.7.7", 42000)).items():
        fake.setenv(k, v)
    bus, desc = open_bus({"udp_hop_limit": 0}, default_group=UdpGroup("239.4.5.6", 41000))
    assert (bus.kwargs["channel"], bus.kwargs["port"]) == ("239.7.7.7", 42000)
    assert "no vcan0" in desc
    bus, _ = open_bus({"udp_port": 43000})
    assert bus.kwargs["port"] == 43000


def test_udp_fallback_without_group_uses_python_can_default(fake):
    bus, _ = open_bus({})
    assert bus.kwargs["channel"] == can.interfaces.udp_multicast.UdpMulticastBus.DEFAULT_GROUP_IPv4
    assert bus.kwargs["hop_limit"] == 0


def test_bad_options(fake):
    with pytest.raises(ValueError, match="--udp-hop-limit: expected an integer 0..255, got 300"):
        open_bus({"udp_hop_limit": 300})
    with pytest.raises(ValueError, match="open_bus option 'hop': expected one of"):
        open_bus({"hop": 1})
    fake.setenv("CAN_HIL_UDP_GROUP", "10.0.0.1")
    with pytest.raises(ValueError, match="expected a multicast IP address, got '10.0.0.1'"):
        open_bus({})


def test_unusable_bus_raises_one_line_bus_error():
    with pytest.raises(BusError, match="interface=nosuch channel=x: Unknown interface") as info:
        open_bus({"interface": "nosuch", "channel": "x"})
    assert isinstance(info.value, OSError) and "\n" not in str(info.value)
    # socketcan: either the kernel has no CAN (this CI) or there is no such device.
    with pytest.raises(BusError, match="interface=socketcan channel=nosuch0"):
        open_bus({"interface": "socketcan", "channel": "nosuch0"})


def test_choose_udp_group_is_admin_scoped():
    import ipaddress
    groups = {choose_udp_group() for _ in range(20)}
    assert len(groups) > 1
    for g in groups:
        assert ipaddress.ip_address(g.group) in ipaddress.ip_network("239.0.0.0/8")
        assert 1024 < g.port < 65536


def test_own_ids_and_filters():
    db = load_database()
    assert own_ids("TCU") == {0xA1, 0x1A1, 0x5A0, 0x7E9, 0x7F1}  # 0x7F1: XCP_TCU_Response
    assert own_ids("PLANT") == {0xA0, 0x1A0, 0xA4, 0x5B0, 0x5B1}  # 0xA4: DRIVER_Demand (the rest of the vehicle)
    ids = {f["can_id"] for f in receive_filters("TCU")}
    assert ids == {m.frame_id for m in db.messages} - own_ids("TCU")
    with pytest.raises(ValueError, match="node 'ECU': not in the DBC"):
        own_ids("ECU")


def test_netns_command_shape():
    cmd = netns_command(["python", "-c", "print('a b')"])
    assert cmd[:2] == ["unshare", "-n"] and cmd[-3:] == ["python", "-c", "print('a b')"]
    with pytest.raises(ValueError):
        netns_command([])


UDP_SCRIPT = textwrap.dedent("""
    import json
    from dbc.bus import open_bus
    from dbc.node.frame_io import NodeIO
    out = {}
    tcu, out["tcu"] = open_bus({}, node="TCU")
    plant, out["plant"] = open_bus({}, node="PLANT")
    spy, _ = open_bus({})
    tcu_io, plant_io = NodeIO("TCU", ("PLANT_Speeds",)), NodeIO("PLANT", ("TCU_ValveCmd",))
    plant.send(plant_io.frame("PLANT_Speeds", dict(TurbineSpeed=400.0, ClutchBSlip=266.5, EngineSpeed=410.0)))
    d = tcu_io.receive(tcu.recv(5.0), 0.0)
    out["tcu_rx"] = [d.name, d.e2e.value, d.signals["ClutchBSlip"]]
    tcu.send(tcu_io.frame("TCU_ValveCmd", dict(ValveB_Current=0.5, ValveA_Current=0.1)))
    # udp_multicast hands a sender its own frame back; a node's socket filter drops it in the
    # kernel (dbc.udp_filter), so the next frame either node reads is the other's
    out["tcu_own"] = tcu.recv(0.3) is None
    got = plant_io.receive(plant.recv(5.0), 0.0)  # not its own PLANT_Speeds: the TCU's command
    out["plant_rx"] = [got.name, got.e2e.value, got.signals["ValveB_Current"], plant_io.own_echoes]
    seen = []
    while (m := spy.recv(1.0)) is not None:
        seen.append(m.arbitration_id)
    out["spy"] = seen
    out["tcu_extra"] = tcu.recv(0.2) is not None
    out["plant_extra"] = plant.recv(0.2) is not None
    for b in (tcu, plant, spy):
        b.shutdown()
    print(json.dumps(out))
""")


def test_udp_multicast_between_two_buses_in_private_netns():
    reason = netns_unavailable_reason()
    if reason:
        pytest.skip(f"needs a private network namespace for udp_multicast: {reason}")
    group = choose_udp_group()  # unique to this run
    env = dict(os.environ, PYTHONPATH=str(ROOT), **udp_env(group))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL"):
        env.pop(var, None)
    done = subprocess.run(netns_command([sys.executable, "-c", UDP_SCRIPT]), env=env,
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert f"channel={group.group} port={group.port} hop_limit=0 kernel filter" in out["tcu"]
    assert out["tcu_rx"][:2] == ["PLANT_Speeds", "ok"]
    assert out["tcu_rx"][2] == pytest.approx(266.5, abs=0.01)
    assert out["tcu_own"]
    assert out["plant_rx"][:2] == ["TCU_ValveCmd", "ok"] and out["plant_rx"][3] == 0
    assert out["plant_rx"][2] == pytest.approx(0.5, abs=1e-4)
    assert out["spy"] == [0xA0, 0xA1]
    assert not out["tcu_extra"] and not out["plant_extra"]


def test_udp_kernel_filter_keeps_only_the_ids_asked_for():
    """dbc.udp_filter: the tester's socket drops the 1 ms traffic in the kernel."""
    import subprocess
    import sys

    from dbc import udp_filter
    from dbc.netns import netns_command, netns_unavailable_reason
    assert udp_filter.id_offset() == 35  # python-can's packing, as the filter knows it
    if netns_unavailable_reason() is not None:
        pytest.skip(f"needs a private network namespace: {netns_unavailable_reason()}")
    code = """
import time, can
from dbc.bus import open_bus
from dbc import udp_filter
rx, _ = open_bus({"interface": "udp_multicast", "channel": "239.1.2.3", "udp_port": 45000})
tx, _ = open_bus({"interface": "udp_multicast", "channel": "239.1.2.3", "udp_port": 45000})
assert udp_filter.attach(rx, [0x7E9, 0x0A0])
for aid in (0x7E9, 0x7E1, 0x0A0, 0x0A1, 0x5B0, 0x0FF, 0x7E9):
    tx.send(can.Message(arbitration_id=aid, data=bytes(8), is_extended_id=False))
time.sleep(0.1)
got = []
while (m := rx.recv(0.05)) is not None:
    got.append(m.arbitration_id)
rx.shutdown(); tx.shutdown()
print(got)
"""
    done = subprocess.run(netns_command([sys.executable, "-c", code]), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str([0x7E9, 0x0A0, 0x7E9])
