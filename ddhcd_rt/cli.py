"""``ddhcd``: the controller's command line.

Subcommands so far: ``config`` (validate and print the effective parameters).
"""

from __future__ import annotations

import argparse
import json
import sys

from .params import ConfigError, load_params


def cmd_config(args: argparse.Namespace) -> int:
    params = load_params(args.config)
    out = params.to_dict()
    out["fingerprint"] = params.fingerprint()
    print(json.dumps(out, indent=2, sort_keys=True))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ddhcd", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("config", help="validate a config file and print the merged parameters")
    c.add_argument("--config", metavar="FILE")
    c.set_defaults(func=cmd_config)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"ddhcd: bad config: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
