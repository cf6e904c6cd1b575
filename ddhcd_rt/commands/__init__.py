"""Subcommands of ``ddhcd``: each module has ``add_subparser(subparsers)``."""

from __future__ import annotations

import json
from typing import Any

MODULES = ("config", "design", "simulate", "reproduce", "bench", "run", "loopback", "protocol")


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
