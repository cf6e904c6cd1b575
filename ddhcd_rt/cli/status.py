"""``ddhcd status``: both nodes' state and counters, from their heartbeats."""

from __future__ import annotations

import argparse
import json
import sys

from ddhcd_rt.config.args import bus_spec, positive_float


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.ops.status import read_status, table

    while True:
        st = read_status(args.bus, args.listen)
        if args.json:
            print(json.dumps(st, indent=2, sort_keys=True), flush=True)
        else:
            if args.watch:
                sys.stdout.write("\x1b[H\x1b[2J")
            print(table(st), flush=True)
        if not args.watch:
            return 0 if st["controller"] else 1


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="state and counters of the controller and the rig")
    p.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL", type=bus_spec)
    p.add_argument("--json", action="store_true")
    p.add_argument("--watch", action="store_true", help="refresh until interrupted")
    p.add_argument("--listen", type=positive_float, default=1.5, metavar="S",
                   help="listen at most this long per refresh (default 1.5)")
    p.set_defaults(func=run)
