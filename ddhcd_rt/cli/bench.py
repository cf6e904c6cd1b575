"""``ddhcd bench``: the cost of the law's step and plan, of the controller node's path per
sample, and of a full design."""

from __future__ import annotations

import argparse
import gc
import logging
import time

from ddhcd_rt.config.args import positive_int, print_result

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.control.gains import validate
    from ddhcd_rt.design.lqr import design

    params = load_params(args.config)
    design(params, "full")  # warm the imports
    t0 = time.perf_counter()
    doc = design(params, "full")
    design_s = time.perf_counter() - t0
    g = validate(doc, params.fingerprint(), params.ddm.sample_period_s)
    from ddhcd_rt.ops import nodebench

    out: dict = {"states": g.n_states, "design_s": design_s}
    gc.disable()
    try:
        # the law alone, step and plan, each timed once a sample
        out["law"] = nodebench.law_time(params, g, args.steps)
        # the node's own time, last frame in -> command out, in process (no sockets):
        # back to back, and with a sleep between samples as the real loop has
        out["node_us"] = {
            "hot": nodebench.node_time(params, g, args.node_samples),
            "after_sleep": nodebench.node_time(params, g, args.node_samples // 5,
                                               sleep_s=params.ddm.sample_period_s * 0.9)}
    finally:
        gc.enable()
    if args.profile:
        log.info("profile of the node path (cProfile, by own time):\n%s",
                 nodebench.profile(params, g, args.node_samples))
    print_result(out, args.json)
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="controller step, plan and node path cost (p50/p99), "
                                     "design time")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--steps", type=positive_int, default=20_000, metavar="N",
                   help="samples of the law alone (step and plan) for law")
    p.add_argument("--node-samples", type=positive_int, default=5000, metavar="N",
                   help="samples through the controller node (in process) for node_us")
    p.add_argument("--profile", action="store_true",
                   help="log a cProfile of the node path (docs/protocol.md, \"Profile\")")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
