"""``ddhcd reproduce``: Figures 11-13 and a summary of the paper's claims."""

from __future__ import annotations

import argparse

from ddhcd_rt.config.args import out_dir, positive_float


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.ops.reproduce import reproduce

    params = load_params(args.config)
    out = out_dir(args.out)
    reproduce(params, out, args.duration, args.reference)
    print((out / "summary.md").read_text())
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="regenerate the paper's Figures 11-13 and a summary")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--out", metavar="DIR", default="out/reproduce")
    p.add_argument("--duration", type=positive_float, default=10.0,
                   help="model seconds per run")
    p.add_argument("--reference", default="sine")
    p.set_defaults(func=run)
