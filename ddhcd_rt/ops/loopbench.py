"""``ddhcd bench --loop``: what the law costs the real-time loop, as ratios to this
machine's own floor measured in the same sitting.

N pairs of real-time loopback runs: the law, and ``--timing-floor`` (the same controller
with its law left out: every sample commanded idle), interleaved, the order alternating
from pair to pair so that a drift of the machine over the pairs falls on both kinds. Each
pair gives its ratios law / floor; the result is their medians over the pairs, beside
each run's own figures (docs/protocol.md, "The law against the floor"). A floor run that
idled samples says the platform could not hold even the loop without a law then: its
ratios are said, and the verdict names the platform, not the law.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from typing import Any

from ddhcd_rt.ops.loopback import MISSED_TARGET_EXIT, STEAL_NOTE, TIMING_TARGETS, loopback
from ddhcd_rt.runtime.summary import holds_during_stream

#: each ratio (law / floor) and the run figure it divides: (section, percentile)
RATIOS: dict[str, tuple[str, str]] = {
    "controller_time_ratio_p50": ("controller_compute_us", "p50"),
    "controller_time_ratio_p99": ("controller_compute_us", "p99"),
    "command_latency_ratio_p99": ("command_latency_us", "p99"),
}
#: the targets of the ratios (medians over the pairs)
TARGETS: dict[str, float] = {"controller_time_ratio_p50": 1.3,
                             "controller_time_ratio_p99": 1.3,
                             "command_latency_ratio_p99": 1.2}

Run = Callable[..., dict[str, Any]]


def run_figures(out: dict[str, Any]) -> dict[str, Any]:
    """The figures of one loopback run that the bench compares (times in us)."""
    def pct(section: str) -> dict[str, float | None]:
        d = out.get(section) or {}
        return {"p50": d.get("p50"), "p99": d.get("p99")}

    return {"timing_floor": bool(out.get("timing_floor")), "law": out.get("law"),
            "worked": bool(out["worked"]),
            "samples": out.get("samples", 0), "idled_samples": out.get("deadline_misses", 0),
            "controller_compute_us": pct("controller_compute_us"),
            "command_latency_us": pct("command_latency_us"),
            "rig_lateness_p99_us": (out.get("rig_lateness_us") or {}).get("p99"),
            "holds": holds_during_stream((out.get("controller") or {}).get("transitions", [])),
            "steal_share": out.get("steal_share"),
            "rms_position_error_m": out.get("rms_position_error_m"),
            "wall_s": out.get("wall_s")}


def pair_ratios(law: dict[str, Any], floor: dict[str, Any]) -> dict[str, float]:
    """law / floor of each of ``RATIOS`` (NaN where a figure is missing or the floor's 0)."""
    out = {}
    for name, (section, p) in RATIOS.items():
        a, b = law[section][p], floor[section][p]
        out[name] = a / b if a is not None and b else math.nan
    return out


def loop_bench(pairs: int, duration_s: float, *, run: Run = loopback,
               tick: Callable[[str], None] | None = None,
               **loopback_kw: Any) -> dict[str, Any]:
    """``pairs`` pairs of ``duration_s`` s real-time runs (``run``: :func:`loopback`, given
    ``loopback_kw``: bus, config, gains_path, rig); the result (``judge``d). ``tick`` is
    told each run as it starts (a progress bar)."""
    rows = []
    for i in range(pairs):
        order = ("law", "floor") if i % 2 == 0 else ("floor", "law")
        row: dict[str, Any] = {"order": list(order)}
        for kind in order:
            if tick is not None:
                tick(f"pair {i + 1} {kind}")
            out = run(duration_s=duration_s, timing_floor=kind == "floor", offline=False,
                      **loopback_kw)
            row[kind] = run_figures(out)
            if not out["worked"]:
                row.setdefault("stderr", {})[kind] = out.get("stderr")
        row["ratios"] = pair_ratios(row["law"], row["floor"])
        rows.append(row)
    return judge({"pairs": rows, "duration_s": duration_s})


def judge(res: dict[str, Any]) -> dict[str, Any]:
    """The medians over the pairs, their targets, and what the platform did."""
    rows = res["pairs"]
    ratios = {}
    for name in RATIOS:
        vals = [r["ratios"][name] for r in rows if math.isfinite(r["ratios"][name])]
        ratios[name] = statistics.median(vals) if vals else math.nan
    res["ratios"] = ratios
    res["targets"] = {n: {"value": ratios[n], "target": t,
                          "met": None if math.isnan(ratios[n]) else ratios[n] <= t}
                      for n, t in TARGETS.items()}
    res["targets_missed"] = [n for n, t in res["targets"].items() if t["met"] is False]
    runs = [r[k] for r in rows for k in ("law", "floor")]
    res["worked"] = bool(runs) and all(x["worked"] for x in runs)
    steals = [x["steal_share"] for x in runs if x["steal_share"] is not None]
    res["steal_share_max"] = max(steals) if steals else None
    res["floor_idled_samples"] = sum(r["floor"]["idled_samples"] for r in rows)
    res["law_idled_samples"] = sum(r["law"]["idled_samples"] for r in rows)
    res["ok"] = res["worked"] and not res["targets_missed"]
    return res


def verdict(res: dict[str, Any]) -> tuple[str, int]:
    """One line and the exit code: ``OK`` (0), ``MISSED`` (``MISSED_TARGET_EXIT``) with
    each missed ratio, ``FAILED`` (1) when a run did not work. Where the floor itself
    idled samples, or the host stole more than ``STEAL_NOTE`` of the CPUs' time, the line
    says so: the platform's, not the law's."""
    if not res["worked"]:
        bad = [f"pair {i + 1} {k}" for i, r in enumerate(res["pairs"])
               for k in ("law", "floor") if not r[k]["worked"]]
        return "FAILED: a run did not work (" + ", ".join(bad or ["no pair"]) + ")", 1
    notes = []
    if res["floor_idled_samples"]:
        notes.append(f"the floor runs idled {res['floor_idled_samples']} samples: the "
                     "platform did not hold the loop without a law")
    steal = res["steal_share_max"]
    if steal is not None and steal > STEAL_NOTE:
        notes.append(f"the host took up to {100 * steal:.0f} % of the CPUs' time (steal)")
    tail = f" ({'; '.join(notes)})" if notes else ""
    missed = [f"{n} {res['targets'][n]['value']:.2f} > {res['targets'][n]['target']:.2f}"
              for n in res["targets_missed"]]
    if missed:
        return "MISSED: " + "; ".join(missed) + tail, MISSED_TARGET_EXIT
    return "OK: " + ", ".join(f"{n} {v:.2f}" for n, v in res["ratios"].items()) + tail, 0


def with_floor(out: dict[str, Any], floor: dict[str, Any]) -> dict[str, Any]:
    """A real-time loopback's result (``loopback.judge``d) judged against a floor run of
    the same sitting (``ddhcd loopback --with-floor``): the absolute timing targets give
    way to the ratios' (``TARGETS``), which count towards the exit code with the tracking
    ones; the floor run's figures are under ``floor``, the ratios under ``ratios``. A
    floor that did not work gives no ratio (their targets then unjudged)."""
    floor_f = run_figures(floor)
    ratios = pair_ratios(run_figures(out), floor_f) if floor_f["worked"] else {
        n: math.nan for n in RATIOS}
    out["floor"], out["ratios"] = floor_f, ratios
    targets = {n: t for n, t in out.get("targets", {}).items() if n not in TIMING_TARGETS}
    for name, limit in TARGETS.items():
        v = ratios[name]
        targets[name] = {"value": v, "target": limit, "met": None if math.isnan(v) else v <= limit}
    out["targets"] = targets
    out["targets_missed"] = [n for n, t in targets.items() if t["met"] is False]
    out["ok"] = out["worked"] and not out["targets_missed"]
    return out
