"""`tcu-hil diag`: a UDS tester for the TCU (udsoncan over can-isotp), on the bus options of
`tcu-hil run`. Requests go to 0x7E1, responses come on 0x7E9 (docs/diagnostics.md).

  tcu-hil diag dtc                  DTCs with status and freeze frame
  tcu-hil diag clear                clear all DTCs
  tcu-hil diag read kappa1 0x0104   read DIDs by name or number
  tcu-hil diag write kappa1 24      write a calibration DID (unlocks first; applied at the next shift)
  tcu-hil diag write downshift_speed_kmh 8,11,18,28,30
                                    a table DID: all its values, separated by commas
  tcu-hil diag session extended     change session
  tcu-hil diag reset hard           ECUReset
  tcu-hil diag routine              the neutral idle check (standstill, 1st gear, throttle closed)

Exit code 0: positive response; 1: negative response (the NRC is printed); 2: bad input or no TCU.
"""
from __future__ import annotations

import argparse
import json

from dbc.bus import add_bus_arguments

from hil_scripts.uds.commands import add_commands, execute, format_result


def add_parser(sub):
    p = sub.add_parser("diag", help="UDS tester: DTCs, DIDs, calibration writes, sessions, resets",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timeout", type=float, default=2.0, help="response timeout (s, default 2)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    add_bus_arguments(p)
    add_commands(p.add_subparsers(dest="cmd", required=True, metavar="COMMAND"))
    p.set_defaults(func=run)


def run(args) -> int:
    from udsoncan.exceptions import TimeoutException

    from hil_scripts.uds.client import open_tester
    if args.cmd == "wait":
        raise ValueError("diag wait: a script command (tcu-hil run --diag SCRIPT), not one to run alone")
    try:
        with open_tester(args, request_timeout_s=args.timeout) as client:
            r = execute(client, args)
    except TimeoutException:
        raise ValueError(f"diag {args.cmd}: expected a response on 0x7E9 within {args.timeout:g} s, got none "
                         "(is the TCU running on this bus?)") from None
    print(json.dumps(r) if args.json else format_result(r))
    return 0 if r["ok"] else 1
