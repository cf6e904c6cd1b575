"""``ddhcd chambers retest``: ask a running controller to probe the chambers its health
monitor declared failed, now rather than at the next periodic probe (docs/operations.md,
"Failed chambers")."""

from __future__ import annotations

import argparse

from ddhcd_rt.config.args import bus_spec, nonneg_int, positive_float, print_result
from ddhcd_rt.core.paths import DEFAULT_KEY
from ddhcd_rt.core.timing import BANK_NAMES


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.core.errors import UsageError
    from ddhcd_rt.ops.gain_client import GainClient
    from ddhcd_rt.wire.gain_transfer import load_key

    if args.index is not None and args.index >= 0xFF:
        raise UsageError(f"--index {args.index}: a chamber's index, 0-based (0-254)")
    bank = None if args.bank is None else BANK_NAMES.index(args.bank)
    with GainClient(args.bus, timeout_s=args.timeout, key=load_key(args.key)) as c:
        out = c.retest(bank, args.index)
    chambers = out["probing"]
    if args.json:
        print_result(out, True)
    elif chambers:
        names = ", ".join(f"{e['bank']} {e['index']}" for e in chambers)
        print(f"ddhcd chambers: probing {names} at the next sample; `ddhcd status` shows "
              "whether they come back (two delivering probe strokes in a row)")
    else:
        print("ddhcd chambers: no failed chamber matches: nothing to probe")
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("chambers", help="the chamber health monitor of a running controller")
    a = p.add_subparsers(dest="action", required=True)
    q = a.add_parser("retest", help="probe the failed chambers now (a probe stroke each; "
                                    "two that deliver bring a chamber back)")
    q.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL", type=bus_spec)
    q.add_argument("--bank", choices=BANK_NAMES, default=None,
                   help="only this bank's failed chambers (default: both)")
    q.add_argument("--index", type=nonneg_int, default=None, metavar="N",
                   help="only chamber N (0-based) of the bank(s)")
    q.add_argument("--key", default=DEFAULT_KEY, metavar="FILE",
                   help=f"the upload key (default {DEFAULT_KEY}, root-only): a probe lets "
                        "a chamber stroke, so the request is signed")
    q.add_argument("--timeout", type=positive_float, default=15.0, metavar="S",
                   help="wait this long for the answer")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=run)
