"""``ddhcd reproduce``: Figures 11-13 and a summary of the paper's claims."""

from __future__ import annotations

import argparse

from ddhcd_rt.config.args import out_dir, positive_float, print_result


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.ops.reproduce import reproduce

    params = load_params(args.config)
    out = out_dir(args.out)
    summary = reproduce(params, out, args.duration, args.reference, quiet=args.json)
    if args.json:
        print_result(summary, True)
    else:
        print((out / "summary.md").read_text())
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="regenerate the paper's Figures 11-13 and a summary")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--out", metavar="DIR", default="out/reproduce")
    p.add_argument("--duration", type=positive_float, default=10.0,
                   help="model seconds per run")
    p.add_argument("--reference", default="sine")
    p.add_argument("--json", action="store_true",
                   help="print the summary as JSON (it is in DIR/summary.json too)")
    p.set_defaults(func=run)
