"""`tcu-hil busload`: worst-case bus load of the message set at 500 kbit/s and 1 Mbit/s."""
from __future__ import annotations

import argparse

from dbc import DBC_PATH, load_dbc
from dbc.busload import BITRATES, CONTROL_LIMIT, CONTROL_LIMIT_BITRATE, bus_load


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "busload",
        help="bus load of the DBC (worst-case bit stuffing) at 500 kbit/s and 1 Mbit/s",
        description="Per-message and total bus load from frame lengths and GenMsgCycleTime, "
                    "with worst-case bit stuffing. Exit code 1 if the control set "
                    f"exceeds {CONTROL_LIMIT:.0%} of {CONTROL_LIMIT_BITRATE // 1000} kbit/s.")
    p.add_argument("--dbc", default=str(DBC_PATH), metavar="FILE",
                   help="DBC file (default: the shipped message set)")
    p.set_defaults(func=run)
    return p


def _kbit(bitrate: int) -> str:
    return f"{bitrate // 1000}k" if bitrate < 1_000_000 else f"{bitrate // 1_000_000}M"


def format_report(load) -> str:
    head = f"{'message':<18} {'id':>5} {'dlc':>3} {'period':>7} {'bits':>4} {'kbit/s':>7}" + \
        "".join(f" {'@' + _kbit(b):>7}" for b in BITRATES) + "  set"
    lines = [head, "-" * len(head)]
    for m in load.messages:
        period = f"{m.cycle_time_ms} ms" if m.cycle_time_ms else "-"
        loads = "".join(f" {m.load(b):>7.1%}" for b in BITRATES)
        tag = "control" if m.name in load.control_names else ""
        lines.append(f"{m.name:<18} {m.frame_id:>#5x} {m.dlc:>3} {period:>7} {m.frame_bits:>4} "
                     f"{m.bits_per_s / 1000:>7.1f}{loads}  {tag}")
    lines.append("-" * len(head))
    for label, bits, fn in (("control set", load.control_bits_per_s, load.control_load),
                            ("whole set", load.total_bits_per_s, load.total_load)):
        loads = "".join(f" {fn(b):>7.1%}" for b in BITRATES)
        lines.append(f"{label:<18} {'':>5} {'':>3} {'':>7} {'':>4} {bits / 1000:>7.1f}{loads}")
    verdict = "OK" if load.control_ok else "EXCEEDED"
    lines.append(f"control set limit {CONTROL_LIMIT:.0%} of {_kbit(CONTROL_LIMIT_BITRATE)}bit/s: "
                 f"{verdict} ({load.control_load(CONTROL_LIMIT_BITRATE):.1%})")
    over = [_kbit(b) for b in BITRATES if load.total_load(b) >= 1.0]
    if over:
        lines.append(f"whole set does not fit at {', '.join(over)}bit/s: review frames need a "
                     "faster or virtual bus there")
    uncounted = [m.name for m in load.messages if not m.cycle_time_ms]
    if uncounted:
        lines.append(f"not counted (no GenMsgCycleTime): {', '.join(uncounted)}")
    lines.append("frame bits: worst-case stuffing incl. 3-bit inter-frame space (Davis et al. 2007)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    load = bus_load(load_dbc(args.dbc))  # ValueError names the file and the reason
    print(format_report(load))
    return 0 if load.control_ok else 1
