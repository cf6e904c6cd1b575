"""``ddhcd loopback``: the controller and the plant emulator as two processes on one bus."""

from __future__ import annotations

import argparse

from . import print_result


def run(args: argparse.Namespace) -> int:
    from ..loopback import loopback

    out = loopback(bus=args.bus, duration_s=args.duration, reference=args.reference,
                   lockstep=args.lockstep, gains_path=args.gains, config=args.config,
                   offline=not args.no_offline)
    if args.json:
        print_result(out, True)
    else:
        print_result({k: v for k, v in out.items() if k not in ("controller", "rig")}, False)
    return 0 if out["ok"] else 1


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("loopback", help="controller + plant emulator on one bus (the main job)")
    p.add_argument("--bus", default=None, metavar="INTERFACE:CHANNEL",
                   help="default: socketcan:vcan0 where it is up, else udp_multicast")
    p.add_argument("--duration", type=float, default=10.0, help="seconds (default 10)")
    p.add_argument("--reference", default=None)
    p.add_argument("--lockstep", action="store_true",
                   help="the rig advances when the command arrives (deterministic)")
    p.add_argument("--gains", default=None, metavar="GAINS.json",
                   help="default: the shipped gains for the default parameters")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--no-offline", action="store_true",
                   help="skip the offline run of the same reference")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
