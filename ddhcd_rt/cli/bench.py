"""``ddhcd bench``: the cost of the law's step and plan, of the controller node's path per
sample, and of a full design; with ``--loop``, the law's cost in the real-time loop as
ratios to this machine's floor (``ops.loopbench``)."""

from __future__ import annotations

import argparse
import gc
import logging
import time

from ddhcd_rt.config.args import (
    LAWS,
    bus_spec,
    positive_float,
    positive_int,
    print_result,
    progress,
)

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    if args.loop:
        return _loop(args)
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
        if out["law"]["law"] == "compiled":   # and the reference it stands in for
            out["law_python"] = nodebench.law_time(params, g, args.steps, law="python")
            p99 = out["law"]["step_plan_us"]["p99"]
            out["targets"] = {"compiled_step_plan_p99_us": {
                "value": p99, "target": nodebench.LAW_TARGET_US,
                "met": p99 <= nodebench.LAW_TARGET_US}}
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


def _loop(args: argparse.Namespace) -> int:
    """``--loop``: the pairs of loopback runs; exit 0 (targets met), 6 (one missed: the
    verdict says which), 1 (a run did not work)."""
    from ddhcd_rt.ops import loopbench
    from ddhcd_rt.ops.harness import CpuBurner

    bar = progress(None, desc="loop pairs", unit="run", quiet=args.json,
                   total=2 * args.pairs)
    with CpuBurner(args.stress) as burner:
        res = loopbench.loop_bench(
            args.pairs, args.duration, bus=args.bus, config=args.config,
            gains_path=args.gains,
            extra_ctl_args=("--law", args.law) if args.law else (),
            tick=(lambda what: bar.update(1)) if bar is not None else None)
    if bar is not None:
        bar.close()
    if burner is not None:
        res["stress"] = burner
    text, code = loopbench.verdict(res)
    res["verdict"] = text
    if args.json:
        print_result(res, True)
    else:
        print(text)
        for i, r in enumerate(res["pairs"]):
            print(f"pair {i + 1}: " + ", ".join(f"{k} {v:.2f}" for k, v in r["ratios"].items()))
    return code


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
    loop = p.add_argument_group(
        "the loop", "--loop: pairs of real-time loopback runs, the law and --timing-floor "
                    "interleaved; their ratios law/floor (docs/protocol.md, \"The law "
                    "against the floor\")")
    loop.add_argument("--loop", action="store_true",
                      help="measure the loop's ratios to this machine's floor instead")
    loop.add_argument("--pairs", type=positive_int, default=3, metavar="N",
                      help="pairs of runs (default 3)")
    loop.add_argument("--duration", type=positive_float, default=30.0, metavar="S",
                      help="seconds of each run (default 30)")
    loop.add_argument("--stress", action="store_true",
                      help="a CPU-bound process on the other core over all the runs")
    loop.add_argument("--bus", default=None, metavar="INTERFACE:CHANNEL", type=bus_spec,
                      help="default: as ddhcd loopback")
    loop.add_argument("--gains", default=None, metavar="GAINS.json",
                      help="default: the shipped gains for the default parameters")
    loop.add_argument("--law", choices=LAWS, default=None,
                      help="the controller's law in the law's runs (ddhcd run --law)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
