"""``ddhcd run``: the controller process on a CAN bus."""

from __future__ import annotations

import argparse

from ..gains import load
from ..params import load_params
from . import write_summary


def run(args: argparse.Namespace) -> int:
    from ..bus import open_bus
    from ..controller import Controller
    from ..node import ControllerNode, log_stderr
    from ..protocol import RIG_TO_CTRL
    from ..references import position_reference

    params = load_params(args.config)
    gains = load(args.gains, params.fingerprint(), params.ddm.sample_period_s)
    ref = position_reference(params, args.reference)
    ctl = Controller(gains, params.ddm.chambers_per_bank, ref,
                     params.control.rod_pressure_reference_pa, params.ddm.sample_period_s)
    bus = open_bus(args.bus, receive_ids=RIG_TO_CTRL)
    if args.rt_priority or args.cpu is not None:
        from ..rt import realtime_setup

        log_stderr("ddhcd: real-time: " + realtime_setup(args.rt_priority or None, args.cpu))
    try:
        node = ControllerNode(ctl, bus, sample_period_s=params.ddm.sample_period_s,
                              n_chambers=params.ddm.chambers_per_bank,
                              duration_s=args.duration, end_after_silence_s=args.end_after_silence,
                              timeout_samples=(args.sample_timeout / params.ddm.sample_period_s
                                               if args.sample_timeout else 2.0),
                              record=args.record, log=log_stderr)
        summary = node.run()
    finally:
        bus.shutdown()
    summary["bus"] = args.bus
    write_summary(summary, args.summary)
    return 0 if summary["state"] != "FAULT" else 1


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the controller on a CAN bus")
    p.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL",
                   help="python-can interface and channel, e.g. socketcan:vcan0")
    p.add_argument("--gains", required=True, metavar="GAINS.json")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--reference", metavar="NAME|FILE.csv", default=None)
    p.add_argument("--record", metavar="LOG", help="python-can log of the bus (.asc/.blf/.log)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--end-after-silence", type=float, default=None, metavar="S",
                   help="stop when no frame came for S seconds after the stream began")
    p.add_argument("--summary", metavar="FILE.json", help="write the summary here")
    p.add_argument("--sample-timeout", type=float, default=None, metavar="S",
                   help="HOLD when no complete sample came for S seconds (default: two "
                        "sample periods; a lock-step rig needs longer)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="SCHED_FIFO priority of the loop (0: leave the scheduler alone)")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    p.set_defaults(func=run)
