"""Subcommands of ``ddhcd``: each module has ``add_subparser(subparsers)``."""

from __future__ import annotations

import json
from typing import Any

MODULES = ("config", "design", "simulate", "reproduce", "bench", "run", "loopback", "protocol",
           "gains", "status")


def print_result(data: dict[str, Any], as_json: bool) -> None:
    """JSON (sorted, indented) or an aligned key/value table."""
    if as_json:
        print(json.dumps(data, indent=2, sort_keys=True))
        return
    for k, v in data.items():
        if isinstance(v, dict):
            print(f"{k}:")
            for kk, vv in v.items():
                print(f"  {kk:32s} {vv:.6g}" if isinstance(vv, float) else f"  {kk:32s} {vv}")
        else:
            print(f"{k:34s} {v:.6g}" if isinstance(v, float) else f"{k:34s} {v}")


def write_summary(summary: dict[str, Any], path: str | None) -> None:
    """A node's end-of-run summary: to ``path`` if given, else to stdout (JSON)."""
    text = json.dumps(summary, indent=2, sort_keys=True)
    if path:
        from pathlib import Path

        Path(path).write_text(text + "\n")
    else:
        print(text)


def dispatch(prog: str, args: Any, refusals: tuple[tuple[type, str, int], ...]) -> int:
    """Run a parsed subcommand; a refusal (exception type, what it means, exit code) ends
    it with one clear line on stderr instead of a traceback."""
    import sys

    try:
        return args.func(args)
    except tuple(t for t, _, _ in refusals) as exc:
        for typ, what, code in refusals:
            if isinstance(exc, typ):
                print(f"{prog}: {what}: {exc}", file=sys.stderr)
                return code
        raise  # pragma: no cover - every type above is in the table
