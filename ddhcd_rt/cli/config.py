"""``ddhcd config``: validate a config file and print the merged parameters."""

from __future__ import annotations

import argparse
import json


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    params = load_params(args.config)
    out = params.to_dict()
    out["fingerprint"] = params.fingerprint()
    print(json.dumps(out, indent=2, sort_keys=True))
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="validate a config file and print the merged parameters")
    p.add_argument("--config", metavar="FILE")
    p.set_defaults(func=run)
