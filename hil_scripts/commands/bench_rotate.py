"""`tcu-hil bench rotate`: benchmark (not a test) of the recorder's rotation at hour scale.

Writes HOURS of a bus profile's traffic (every message of its DBC at its period, payloads
that change every frame, timestamps on a 1 µs grid) through the recorder's journal writer
in one pass into two journals: one unrotated, one with ``--rotate SPEC``. Then checks that the parts, read in
order, are byte for byte the unrotated journal (every frame in exactly one part, none lost
and none repeated) and prints frames, parts, sizes and the time each pass took.

    tcu-hil bench rotate --hours 1 --rotate 10min --out runs/rotate
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import can

from dbc.profiles import add_profile_argument, get_profile
from hil_scripts.nodes.recorder import PartLogger, journal_parts, parse_rotate


def add_to(bsub) -> None:
    p = bsub.add_parser("rotate", help="the recorder's --rotate over an hour-scale trace", description=__doc__)
    p.add_argument("--hours", type=float, default=1.0, help="length of the synthetic trace (default 1 h)")
    p.add_argument("--rotate", type=parse_rotate, default=parse_rotate("10min"), metavar="SIZE|DURATION",
                   help="as the recorder's --rotate (default 10min)")
    p.add_argument("--out", type=Path, default=Path("runs/bench-rotate"), help="output directory")
    p.add_argument("--keep", action="store_true", help="keep the journals (several GB an hour)")
    add_profile_argument(p)
    p.set_defaults(func=run)


def bus_traffic(profile_name: str, seconds: float):
    """Every message of the profile's DBC at its period, in period order within each ms,
    payload bytes from a per-message running count."""
    db = get_profile(profile_name).database()
    msgs = [(m.frame_id, m.length, max(int(round((m.cycle_time or 0))), 0), m.is_extended_frame)
            for m in db.messages if m.cycle_time]
    count = [0] * len(msgs)
    for ms in range(int(round(seconds * 1000))):
        t = ms / 1000.0
        for i, (fid, length, period, ext) in enumerate(msgs):
            if ms % period:
                continue
            count[i] += 1
            c = count[i]
            data = bytes((c >> (8 * (j % 4))) & 0xFF for j in range(length))
            yield can.Message(timestamp=t + i * 1e-6, arbitration_id=fid, data=data, is_extended_id=ext,
                              is_fd=length > 8)


def _write_both(whole: Path, parted: Path, rotate, profile: str, seconds: float) -> tuple[int, float, float]:
    """One pass of the traffic into both journals; the time each writer took."""
    writers = []
    for base, rot in ((whole, None), (parted, rotate)):
        base.parent.mkdir(parents=True, exist_ok=True)
        writers.append(PartLogger(base, rot, channel="vcan0"))
    spent = [0.0, 0.0]
    clock = time.perf_counter
    n = 0
    for msg in bus_traffic(profile, seconds):
        for i, w in enumerate(writers):
            t = clock()
            w.on_message_received(msg)
            spent[i] += clock() - t
        n += 1
    for w in writers:
        w.stop()
    return n, spent[0], spent[1]


def _digest(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
    return h.hexdigest()


def run(args) -> int:
    if not args.hours > 0:
        raise ValueError(f"--hours: expected > 0, got {args.hours}")
    seconds = args.hours * 3600.0
    args.out.mkdir(parents=True, exist_ok=True)
    whole, parted = args.out / "whole" / "trace.log", args.out / "rotated" / "trace.log"
    for d in (whole.parent, parted.parent):
        shutil.rmtree(d, ignore_errors=True)
    print(f"tcu-hil bench rotate: {args.hours:g} h of {args.bus_profile} traffic, rotated by "
          f"{'size ' + str(args.rotate[0]) + ' B' if args.rotate[0] else 'duration ' + format(args.rotate[1], 'g') + ' s'}")
    n1, t1, t2 = _write_both(whole, parted, args.rotate, args.bus_profile, seconds)
    n2 = n1
    print(f"  unrotated: {n1} frames, {whole.stat().st_size / 1e6:.1f} MB, writer {t1:.1f} s ({n1 / t1:,.0f} frames/s)")
    parts = journal_parts(parted)
    sizes = [p.stat().st_size for p in parts]
    print(f"  rotated:   {n2} frames in {len(parts)} parts ({min(sizes) / 1e6:.1f}-{max(sizes) / 1e6:.1f} MB) "
          f"writer {t2:.1f} s ({n2 / t2:,.0f} frames/s)")
    same = _digest([whole]) == _digest(parts)
    lines = sum(sum(1 for _ in open(p, "rb")) for p in parts)
    print(f"  the parts in order {'are' if same else 'are NOT'} the unrotated journal byte for byte "
          f"({lines} lines in the parts, {n1} frames written)")
    result = {"hours": args.hours, "bus_profile": args.bus_profile, "rotate": {"bytes": args.rotate[0],
              "seconds": args.rotate[1]}, "frames": n1, "parts": len(parts), "part_bytes": sizes,
              "unrotated_bytes": whole.stat().st_size, "unrotated_s": round(t1, 1), "rotated_s": round(t2, 1),
              "identical": same, "lines_in_parts": lines}
    if not args.keep:
        shutil.rmtree(whole.parent)
        shutil.rmtree(parted.parent)
    (args.out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"  written to {args.out}/bench.json")
    return 0 if same and lines == n1 == n2 else 1
