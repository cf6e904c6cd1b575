"""``ddhcd protocol``: facts about the wire protocol (bus load)."""

from __future__ import annotations

import argparse

from ddhcd_rt.config.args import print_result


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.wire.protocol import Codec, bus_load

    bl = bus_load(Codec())
    if args.json:
        print_result(bl, True)
        return 0
    print(f"{'frame':12s} {'id':>6s} {'cycle ms':>9s} {'bits':>5s} {'bit/s':>9s}")
    for r in bl["frames"]:
        print(f"{r['frame']:12s} {r['id']:>6s} {r['cycle_ms']:9d} {r['bits']:5d} "
              f"{r['bit_s']:9.0f}")
    print(f"total {bl['bits_per_second']:.0f} bit/s (worst-case bit stuffing)")
    for rate, load in bl["load"].items():
        print(f"  at {int(rate) // 1000} kbit/s: {load:.1%} load, {1 - load:.1%} free")
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("protocol", help="wire protocol facts")
    p.add_argument("--bus-load", action="store_true", help="bus load at 500 kbit/s and 1 Mbit/s")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
