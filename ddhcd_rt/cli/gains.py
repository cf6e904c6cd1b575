"""``ddhcd gains upload|show|rollback|keygen``: change a running controller's gains over
CAN (authenticated ISO-TP transfer, docs/operations.md)."""

from __future__ import annotations

import argparse

from ddhcd_rt.config.args import bus_spec, new_file, positive_float, print_result
from ddhcd_rt.core.paths import DEFAULT_KEY


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.control.gains import read_document
    from ddhcd_rt.ops.gain_client import GainClient
    from ddhcd_rt.wire.gain_transfer import load_key, write_key

    if args.action == "keygen":
        write_key(args.out)
        print(f"ddhcd gains: wrote a new key to {args.out} (mode 0600); give the controller "
              "the same file (systemd: LoadCredential=gain-key:...)")
        return 0
    key = load_key(args.key) if args.key else None
    doc = read_document(args.file) if args.action == "upload" else None
    with GainClient(args.bus, timeout_s=args.timeout, key=key) as c:
        if args.action == "upload":
            out = c.upload(doc)
            print_result({"uploaded": out["id"], "active_from_sample": out["sample"],
                          "previous_id": out["previous_id"], "read_back": "ok"}, args.json)
        elif args.action == "rollback":
            out = c.rollback()
            print_result({"active": out["id"], "active_from_sample": out["sample"],
                          "previous_id": out["previous_id"]}, args.json)
        else:
            print_result(c.show(), args.json)
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gains", help="upload, show or roll back a running controller's gains")
    a = p.add_subparsers(dest="action", required=True)
    for name, what in (("upload", "write, activate and read back a gain set"),
                       ("show", "the active set, its id and source"),
                       ("rollback", "back to the previous set")):
        q = a.add_parser(name, help=what)
        if name == "upload":
            q.add_argument("file", metavar="GAINS.json")
        q.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL", type=bus_spec)
        if name != "show":
            q.add_argument("--key", default=DEFAULT_KEY, metavar="FILE",
                           help=f"the upload key (default {DEFAULT_KEY}, root-only)")
        else:
            q.add_argument("--key", default=None, metavar="FILE",
                           help="the upload key: with it, the answer is checked to come "
                                "from the controller (its MAC)")
        q.add_argument("--timeout", type=positive_float, default=15.0, metavar="S",
                       help="wait this long for each answer")
        q.add_argument("--json", action="store_true")
        q.set_defaults(func=run)
    k = a.add_parser("keygen", help="create a new upload key file (mode 0600)")
    k.add_argument("--out", default=DEFAULT_KEY, metavar="FILE", type=new_file)
    k.set_defaults(func=run)
