"""``ddhcd``: design, simulate and run the controller, upload its gains, watch it.

Each subcommand lives in a module of its own here, with ``add_subparser(subparsers)``;
it imports what it needs when it runs, so ``ddhcd --help`` and ``ddhcd run`` load
neither the design tools nor the fault runner. One whose optional dependency is missing
fails alone, with what to install, not the whole command (as cantools' subparsers do).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ddhcd_rt.config.args import add_verbosity, dispatch, finish_parser

MODULES = ("config", "design", "simulate", "reproduce", "bench", "run", "loopback", "protocol",
           "gains", "chambers", "commission", "identify", "status", "live", "plot", "robustness",
           "energy")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ddhcd", description=__doc__.splitlines()[0])
    add_verbosity(ap)
    sub = ap.add_subparsers(dest="cmd")
    for name in MODULES:
        importlib.import_module(f"{__name__}.{name}").add_subparser(sub)
    finish_parser(ap, sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.cmd is None:  # a bare ``ddhcd``: what there is to run
        ap.print_help()
        return 0
    return dispatch("ddhcd", args)


if __name__ == "__main__":
    sys.exit(main())
