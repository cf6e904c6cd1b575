"""``ddhcd``: design, simulate and run the controller, upload its gains, watch it.

Each subcommand lives in its own module under ``ddhcd_rt/commands``; one whose optional
dependency is missing fails alone, with a message, not the whole command.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .commands import MODULES, dispatch


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ddhcd", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in MODULES:
        importlib.import_module(f".commands.{name}", __package__).add_subparser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    return dispatch("ddhcd", build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
