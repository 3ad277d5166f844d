"""Kernel receive filter for python-can's udp_multicast bus, by CAN ID.

SocketCAN and most hardware drop unwanted IDs before a frame reaches the process;
udp_multicast cannot, and python-can filters in Python after reading and unpacking each
datagram (~14 µs a frame). A process that wants a few frames of a 7000-frame/s bus (the
diagnostic tester) then spends its time reading the rest, and on a loaded machine falls
seconds behind. ``attach(bus, ids)`` puts a classic BPF socket filter on the bus's socket
that keeps only datagrams carrying one of ``ids``.

It relies on python-can's packing (msgpack map, keys in a fixed order: ``timestamp`` as a
float64, then ``arbitration_id``), so the value sits at a fixed offset. The layout is checked
against ``pack_message`` when attaching; if it differs (another python-can), nothing is
attached and python-can's own filtering still applies.
"""
from __future__ import annotations

import socket
import struct

import can

SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
UDP_HEADER = 8  # a UDP socket's filter sees the datagram from its UDP header
_BPF_LD_B, _BPF_LD_H, _BPF_JEQ, _BPF_RET = 0x30, 0x28, 0x15, 0x06

__all__ = ["attach", "id_offset"]


def id_offset() -> int | None:
    """Offset of the msgpack-encoded arbitration ID in python-can's datagram, or None if the
    packing is not the one this filter knows."""
    from can.interfaces.udp_multicast.utils import pack_message
    offs = set()
    for aid, ts in ((0x7E9, 0.0), (0x0A0, 1.7e9), (0x123, 12.5)):
        b = pack_message(can.Message(arbitration_id=aid, data=b"\0", is_extended_id=False, timestamp=ts))
        key = b"\xaearbitration_id"
        i = b.find(key)
        if i < 0:
            return None
        j = i + len(key)
        want = bytes((0xCC, aid)) if aid < 256 else b"\xcd" + aid.to_bytes(2, "big")
        if b[j:j + len(want)] != want:
            return None
        offs.add(j)
    return offs.pop() if len(offs) == 1 else None


def program(ids, offset: int) -> bytes:
    """The BPF program: keep a datagram whose ID (msgpack uint8 0xCC xx or uint16 0xCD xx xx
    at `offset` of the payload) is one of `ids`."""
    base = UDP_HEADER + offset
    big, small = sorted(i for i in ids if i >= 256), sorted(i for i in ids if i < 256)
    ins: list[list] = [[_BPF_LD_B, 0, 0, base], [_BPF_JEQ, 0, "SMALL", 0xCD], [_BPF_LD_H, 0, 0, base + 1]]
    ins += [[_BPF_JEQ, "KEEP", 0, i] for i in big]
    ins.append([_BPF_RET, 0, 0, 0])
    small_at = len(ins)
    ins += [[_BPF_JEQ, 0, "DROP", 0xCC], [_BPF_LD_B, 0, 0, base + 1]]
    ins += [[_BPF_JEQ, "KEEP", 0, i] for i in small]
    drop_at = len(ins)
    ins.append([_BPF_RET, 0, 0, 0])
    keep_at = len(ins)
    ins.append([_BPF_RET, 0, 0, 0xFFFFFFFF])
    where = {"KEEP": keep_at, "DROP": drop_at, "SMALL": small_at}
    out = b""
    for k, (code, jt, jf, arg) in enumerate(ins):
        jt = where[jt] - k - 1 if isinstance(jt, str) else jt
        jf = where[jf] - k - 1 if isinstance(jf, str) else jf
        out += struct.pack("HBBI", code, jt, jf, arg)
    return out


def attach(bus: can.BusABC, ids) -> bool:
    """Keep only frames with these 11-bit IDs on a udp_multicast bus's socket, in the kernel.
    False (nothing attached) on another bus, another packing, or a kernel that refuses."""
    sock = getattr(getattr(getattr(bus, "wrapped", bus), "_multicast", None), "_socket", None)
    ids = [int(i) for i in ids]
    if not isinstance(sock, socket.socket) or not ids or any(not 0 <= i <= 0x7FF for i in ids):
        return False
    offset = id_offset()
    if offset is None:
        return False
    prog = program(ids, offset)
    n = len(prog) // 8
    import ctypes
    buf = ctypes.create_string_buffer(prog)
    fprog = struct.pack("HL", n, ctypes.addressof(buf))
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError:
        return False
    bus._kernel_filter_program = buf  # kept alive with the bus
    return True
