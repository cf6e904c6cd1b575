"""What the tests of bad input share, in both tiers (the unit tier calls the commands'
``main`` in process, the integration tier runs them): the command lines, the shipped
gain document and edits of it, and the one line a refusal must be."""

from __future__ import annotations

import json
import subprocess
import sys

from ddhcd_rt.control.gains import default_gains_path, gain_set_id

CLI = [sys.executable, "-m", "ddhcd_rt.cli"]
EMU = [sys.executable, "-m", "plant_emulator.cli"]
GAINS = str(default_gains_path())
DEFAULT = json.loads(default_gains_path().read_text())


def doc(**edits):
    """The shipped gain document with ``edits`` (``a__b=v`` sets d["a"]["b"] = v) and
    its id made again."""
    d = json.loads(json.dumps(DEFAULT))
    for path, value in edits.items():
        cur = d
        *head, last = path.split("__")
        for k in head:
            cur = cur[k]
        cur[last] = value
    d["id"] = gain_set_id(d)
    return d


def one_line_error(p: subprocess.CompletedProcess) -> str:
    """The last line a refused command wrote: there is one, and no traceback."""
    assert "Traceback" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert lines, p
    return lines[-1]
