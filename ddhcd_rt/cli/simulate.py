"""``ddhcd simulate``: the runtime controller against the non-linear plant, no CAN."""

from __future__ import annotations

import argparse
import logging

from ddhcd_rt.config.args import add_rig_options, dumps, out_dir, positive_float, print_result

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.control.gains import load
    from ddhcd_rt.ops.simulate import plot, rig_setup, simulate

    params = load_params(args.config)
    gains = load(args.gains, params.fingerprint(), params.ddm.sample_period_s)
    rig = rig_setup(args, params)
    res = simulate(params, gains, args.reference, args.duration, args.full_state, progress=True,
                   shape=args.shape, rig=rig,
                   health="detect" if args.no_isolation else "isolate")
    out = out_dir(args.out)
    m = dict(res.metrics)
    m["gains_id"] = gains.id
    m.update(res.health)
    for e in res.health["chambers_failed"]:
        log.warning("chamber %s:%d declared failed at %.3f s: %s", e["bank"], e["index"],
                    e["t_s"], e["reason"])
    (out / "metrics.json").write_text(dumps(m) + "\n")  # strict JSON: NaN -> null
    try:
        plot(res, str(out / "simulate.png"),
             f"{gains.kind} design ({gains.n_states} states), reference "
             f"{args.reference or params.reference.name}")
    except ImportError:  # without matplotlib: the metrics, and what the plot needs
        log.warning("no %s: the metrics only; the plot needs pip install 'ddhcd[design]'",
                    out / "simulate.png")
    print_result(m, args.json)
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="closed loop against the non-linear plant (no CAN)")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--gains", metavar="GAINS.json", required=True)
    p.add_argument("--shape", action="store_true",
                   help="a reference that asks more flow than the banks deliver is played "
                        "slower until it fits (default: refused, naming the limit)")
    p.add_argument("--reference", metavar="NAME|FILE.csv", default=None)
    p.add_argument("--duration", type=positive_float, default=10.0, help="model seconds")
    p.add_argument("--full-state", action="store_true",
                   help="feed back the true plant state instead of the estimate")
    p.add_argument("--no-isolation", action="store_true",
                   help="detect and report failed chambers, but keep asking them to stroke "
                        "(the comparison for the chamber health monitor)")
    p.add_argument("--out", metavar="DIR", default="out/simulate")
    p.add_argument("--json", action="store_true")
    add_rig_options(p)
    p.set_defaults(func=run)
