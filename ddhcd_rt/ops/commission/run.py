"""``ddhcd commission``: the steps in order, each guarded, each writing its recording and
a JSON summary into the output directory, and ``commission.json`` with all of them."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.errors import CommissionError, UsageError
from ddhcd_rt.ops.commission import closed_loop, conformance, experiment
from ddhcd_rt.ops.commission import steps as S
from ddhcd_rt.ops.commission.law import Limits

log = logging.getLogger(__name__)

#: the steps there are, in their order, and whether each moves the cylinder (asks first)
STEPS: dict[str, bool] = {"listen": False, "conformance": False, "sensors": False,
                          "excite": True, "verify": True}


def parse_steps(text: str) -> list[str]:
    """``listen,sensors`` (any of STEPS, in their order); ``all``: every one."""
    if text == "all":
        return list(STEPS)
    want = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in want if t not in STEPS]
    if bad or not want:
        raise UsageError(f"--steps {text!r}: expected a comma-separated list of "
                         f"{', '.join(STEPS)}, or all")
    return [s for s in STEPS if s in want]


def _stopped(name: str, res: dict[str, Any]) -> str | None:
    """Why a step's result ends the commissioning, or None."""
    if name == "listen" and not res["ok"]:
        return "the rig on the bus is not the config's: " + "; ".join(res["problems"])
    if name == "conformance" and not res["ok"]:
        return "conformance: the rig's firmware fails " + "; ".join(
            f"{c['check']} (seen: {c['seen']})" for c in res["checks"] if not c["pass"])
    if res.get("trip"):
        return (f"{name}: stopped at a limit: {res['trip']} (all chambers idle; the "
                "recording is kept)")
    return None


def commission(params: Params, bus_spec: str, out: Path, limits: Limits,
               steps: list[str], confirm: Callable[[str], bool],
               step_seconds: float = 2.0, gains: str | None = None,
               verify_seconds: float = 12.0, retries: int = experiment.RETRIES,
               excite_seconds: float = 6.0) -> dict[str, Any]:
    """Run ``steps`` against the rig on ``bus_spec``; the summary (also written to
    ``out/commission.json``, with what stands if a step fails). ``confirm(step)`` is
    asked before each step that moves the cylinder; ``retries``: how often an experiment
    a hold of the node voided is played again (``experiment.replayed``)."""
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        raise UsageError(f"--out {out}: not empty (a commissioning writes its recordings "
                         "there and overwrites none)")
    report: dict[str, Any] = {"bus": bus_spec, "steps": {}, "limits": vars(limits).copy(),
                              "ok": False,
                              # what the rig was checked against: ``ddhcd identify``
                              # refuses the recordings under another config
                              "config_fingerprint": params.fingerprint()}

    def save() -> None:
        (out / "commission.json").write_text(json.dumps(report, indent=2, sort_keys=True))

    try:
        for name in steps:
            if STEPS[name] and not confirm(name):
                report["stopped"] = f"{name}: not confirmed"
                save()
                return report
            log.info("step %s", name)
            if name == "listen":
                res = S.listen(params, bus_spec, seconds=step_seconds,
                               record=out / "listen.blf")
            elif name == "conformance":
                res = conformance.conformance(params, bus_spec, out, limits, seconds=step_seconds,
                                    retries=retries)
            elif name == "sensors":
                res = S.sensors(params, bus_spec, out, limits, seconds=step_seconds,
                                retries=retries)
            elif name == "excite":
                res = closed_loop.excite(params, bus_spec, out, limits, gains, excite_seconds)
            else:
                res = closed_loop.verify(params, bus_spec, out, limits, gains, verify_seconds)
            report["steps"][name] = res
            (out / f"{name}.json").write_text(json.dumps(res, indent=2, sort_keys=True))
            why = _stopped(name, res)
            if why:
                raise CommissionError(why)
    except CommissionError as exc:
        report["stopped"] = str(exc)
        save()
        raise
    report["ok"] = True
    save()
    return report
