"""``ddhcd plot``: a figure of a recorded run."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ddhcd_rt.config.args import out_file, print_result
from ddhcd_rt.core.errors import UsageError

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.ops.plot import plot_run

    log_path = Path(args.log)
    if not log_path.is_file():
        raise UsageError(f"{args.log}: no such file")
    out = args.out or str(log_path.with_suffix(".png"))
    try:
        counts = plot_run(log_path, out)
    except UsageError:
        raise  # the reader's own refusal names the file already
    except (ValueError, OSError) as exc:  # python-can's readers: unknown suffix, bad file
        raise UsageError(f"{args.log}: cannot read it as a CAN log: {exc}") from None
    print_result({"out": out, "points": counts}, args.json)
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="a figure of a recorded run (.asc, .blf, .log, .csv; "
                                    "candump -L text)")
    p.add_argument("log", metavar="LOG")
    p.add_argument("--out", metavar="FILE.png|.svg", type=out_file,
                   help="where the figure goes (default: LOG with .png)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
