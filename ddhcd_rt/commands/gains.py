"""``ddhcd gains upload|show|rollback|keygen``: change a running controller's gains over
CAN (authenticated ISO-TP transfer, docs/operations.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import print_result

DEFAULT_KEY = "/etc/ddhcd/gain.key"


def run(args: argparse.Namespace) -> int:
    from ..gainclient import GainClient
    from ..gainproto import KeyFileError, Refused, load_key, write_key

    if args.action == "keygen":
        write_key(args.out)
        print(f"ddhcd gains: wrote a new key to {args.out} (mode 0600); give the controller "
              "the same file (systemd: LoadCredential=gain-key:...)")
        return 0
    try:
        key = load_key(args.key) if args.action in ("upload", "rollback") else None
        if args.action == "upload":
            try:
                doc = json.loads(Path(args.file).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                print(f"ddhcd gains upload: {args.file}: {exc}", file=sys.stderr)
                return 2
        with GainClient(args.bus, timeout_s=args.timeout) as c:
            if args.action == "upload":
                out = c.upload(doc, key)
                print_result({"uploaded": out["id"], "active_from_sample": out["sample"],
                              "previous_id": out["previous_id"], "read_back": "ok"}, args.json)
            elif args.action == "rollback":
                out = c.rollback(key)
                print_result({"active": out["id"], "active_from_sample": out["sample"],
                              "previous_id": out["previous_id"]}, args.json)
            else:
                print_result(c.show(), args.json)
    except KeyFileError as exc:
        print(f"ddhcd gains {args.action}: {exc}", file=sys.stderr)
        return 2
    except Refused as exc:
        print(f"ddhcd gains {args.action}: refused: {exc}", file=sys.stderr)
        return 3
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
        q.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL")
        if name != "show":
            q.add_argument("--key", default=DEFAULT_KEY, metavar="FILE",
                           help=f"the upload key (default {DEFAULT_KEY}, root-only)")
        q.add_argument("--timeout", type=float, default=15.0, metavar="S",
                       help="wait this long for each answer")
        q.add_argument("--json", action="store_true")
        q.set_defaults(func=run)
    k = a.add_parser("keygen", help="create a new upload key file (mode 0600)")
    k.add_argument("--out", default=DEFAULT_KEY, metavar="FILE")
    k.set_defaults(func=run)
