"""The closed-loop steps of ``ddhcd commission``: ``excite``, the identification
experiments (at three operating points a multisine on the position reference and one on
the rod pressure's: ``excitation``), and ``verify``, the gains on the config's reference
with the chamber health monitor beside them (each chamber's delivered fraction). Both
are played by the product's node with its law (``VerifyNode``), guarded by the step's
limits, and recorded for the fit."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.timing import BANK_NAMES
from ddhcd_rt.ops.commission.experiment import (
    NoRigWait,
    experiment_limit_s,
    no_rig,
    play_node,
    read_recording,
)
from ddhcd_rt.ops.commission.law import Limits, LimitWatch
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import open_bus


class VerifyNode(ControllerNode):
    """The controller node with its control law and, given a ``guard``, the chamber
    health monitor (detect only), guarded by the step's limits: it ends ``run_samples``
    samples after RUN began, or at once on a limit (all idle, a hold); the monitor's
    fractions are sampled every ``every`` samples after its warm-up (the chamber table
    is their mean)."""

    def __init__(self, ctl: Any, params: Params, bus_spec: str, *, guard: Any,
                 limits: Limits, run_samples: int, record: str | None, limit_s: float,
                 reference: Any, every: int = 50) -> None:
        super().__init__(ctl, lambda: open_bus(bus_spec, receive_ids=proto.CTRL_RECEIVES),
                         hil=params.hil, sample_period_s=params.ddm.sample_period_s,
                         duration_s=limit_s, record=record, health=guard)
        self.run_samples, self.every = run_samples, every
        self.trip: tuple[int, str] | None = None
        self.k_first: int | None = None
        self._watch = LimitWatch(limits, params.ddm.sample_period_s)
        self.fraction_samples: list[Any] = []
        self.reference = reference   # a ``delayed`` reference: started at the first sample
        self._wait = NoRigWait()

    def _periodic(self, now: float) -> None:
        super()._periodic(now)
        if self._wait.expired(now, self.k_first is not None or self.trip is not None):
            self.stop()

    def on_sample(self, k: int, f: dict, consecutive: bool = True, age_s: float = 0.0,
                  t_in: float | None = None) -> None:
        if self.k_first is None and self.trip is None:
            # the reference starts at the first sample the loop runs on
            self.reference.t0 = (k + 1) * self.ts
        super().on_sample(k, f, consecutive, age_s, t_in)

    def _decide(self, s: Any, t_in: float | None = None) -> None:
        if self.trip is not None:
            self._idle(s.k + 1)
            return
        why = self._watch.check(s)
        if why is not None:
            self.trip = (s.k, why)
            self._idle(s.k + 1)
            self.stop()
            return
        if self.k_first is None:
            self.k_first = s.k
        super()._decide(s, t_in)
        i = s.k - self.k_first
        h = self.health.health if self.health is not None else None
        if h is not None and i >= h.warmup and i % self.every == 0:
            self.fraction_samples.append(h.theta.copy())
        if i >= self.run_samples:
            self.stop()


def rod_following(reference: Any, ref: Any) -> Any:
    """The rod pressure's reference of ``reference`` (one with ``p_rod`` and ``rod(t)``:
    the excitation), moving with the position's from the same start (``ref``, the
    position's ``delayed``: its ``t0``); None for a reference without one."""
    if getattr(reference, "p_rod", None) is None:
        return None
    p0 = reference.p_rod

    def rod(t: float) -> tuple[float, float]:
        return reference.rod(t - ref.t0) if t >= ref.t0 else (p0, 0.0)

    return rod


def _closed_loop(params: Params, bus_spec: str, record: Path, limits: Limits,
                 gains_path: str | None, reference: Any, seconds: float, health: bool
                 ) -> tuple[dict[str, Any], VerifyNode, Any]:
    """The gains (the shipped ones unless given) in closed loop on ``reference`` for
    ``seconds``, guarded, recorded to ``record``; with ``health``, the chamber health
    monitor beside the law (detect only). The summary (tracking, holds by reason), the
    node and the monitor (None without)."""
    from ddhcd_rt.control.feedforward import fit_reference
    from ddhcd_rt.control.gains import default_gains_path, load
    from ddhcd_rt.control.guard import ChamberGuard
    from ddhcd_rt.control.law import Controller
    from ddhcd_rt.control.references import delayed

    gains = load(gains_path or default_gains_path(), params.fingerprint(),
                 params.ddm.sample_period_s)
    # the rig's sample clock has run since it started, and the reference is a function
    # of the sample's time: it is started at the first sample the loop runs on (the
    # sine's fade-in, not mid-way: ``VerifyNode`` sets the start when that sample comes)
    ref = delayed(reference, 0.0)
    fit_reference(params, ref)   # what it asks of the banks, checked as for ddhcd run
    rod = rod_following(reference, ref)
    ctl = Controller(gains, params.ddm.chambers_per_bank, ref,
                     params.control.rod_pressure_reference_pa, params.ddm.sample_period_s,
                     rod_reference=rod)
    guard = ChamberGuard(ctl, params, isolate=False) if health else None
    n = round(seconds / params.ddm.sample_period_s)
    limit_s = experiment_limit_s(seconds)
    node = VerifyNode(ctl, params, bus_spec, guard=guard, limits=limits, run_samples=n,
                      record=str(record), limit_s=limit_s, reference=ref)
    summary = play_node(node, limit_s)
    if node.k_first is None:
        raise no_rig()
    res: dict[str, Any] = {"gains_id": gains.id, "seconds": seconds,
                           "trip": node.trip and node.trip[1], "first_sample": node.k_first,
                           # the samples the loop was to run from first_sample: a
                           # recording that ends before them is truncated (identify)
                           "samples": n}
    if summary is not None:
        rms, mx = summary.rms_position_error_m, summary.max_position_error_m
        res["rms_position_error_mm"] = None if rms is None else round(rms * 1e3, 4)
        res["max_position_error_mm"] = None if mx is None else round(mx * 1e3, 4)
        res["holds"] = summary.holds
        # by reason (a late sample on a loaded machine is the platform's, not the gains')
        reasons: dict[str, int] = {}
        for _, st, why in summary.transitions:
            if st == "HOLD" and why != "shutdown":
                reasons[why] = reasons.get(why, 0) + 1
        res["hold_reasons"] = reasons
    return res, node, guard


def excite(params: Params, bus_spec: str, out: Path, limits: Limits,
           gains_path: str | None = None, seconds: float = 6.0) -> dict[str, Any]:
    """The identification experiments (``excitation``): the closed loop at each
    operating point with a multisine of ``seconds`` on its position reference and one on
    its rod-pressure reference, recorded
    to ``excite.blf``; for each point, where the cylinder stood and how much the
    multisine moved it and the two pressures (the spread about their means)."""
    from ddhcd_rt.ops.commission.excitation import (
        FREQUENCIES_HZ,
        ROD_FREQUENCIES_HZ,
        excitation,
    )

    ex = excitation(params, seconds)
    res, node, _ = _closed_loop(params, bus_spec, out / "excite.blf", limits, gains_path,
                                ex, ex.span_s + 0.5, health=False)
    res["frequencies_hz"] = list(FREQUENCIES_HZ)
    res["rod_pressure_frequencies_hz"] = list(ROD_FREQUENCIES_HZ)
    res["velocity_peak_mm_s"] = round(ex.velocity_peak_m_s * 1e3, 2)
    rec = read_recording(out / "excite.blf")
    ts = params.ddm.sample_period_s
    k0 = node.k_first + 1   # the sample the reference starts at
    points = []
    for sg in ex.segments:
        sel = (rec.k >= k0 + round(sg.t_ms / ts)) & (rec.k < k0 + round(sg.t_end / ts))
        if not sel.any():
            points.append({"position_mm": round(sg.x * 1e3, 3), "samples": 0})
            continue
        x, pp, pr = rec.x[sel], rec.p_piston[sel], rec.p_rod[sel]
        points.append({"position_mm": round(sg.x * 1e3, 3), "samples": int(sel.sum()),
                       "position_mean_mm": round(float(x.mean()) * 1e3, 3),
                       "position_spread_mm": round(float(x.std()) * 1e3, 3),
                       "pressure_mean_bar": {"piston": round(float(pp.mean()) / 1e5, 3),
                                             "rod": round(float(pr.mean()) / 1e5, 3)},
                       "pressure_spread_bar": {"piston": round(float(pp.std()) / 1e5, 3),
                                               "rod": round(float(pr.std()) / 1e5, 3)}})
    res["points"] = points
    return res


def verify(params: Params, bus_spec: str, out: Path, limits: Limits,
           gains_path: str | None = None, seconds: float = 12.0) -> dict[str, Any]:
    """The gains (the shipped ones unless given) in closed loop on the config's
    reference for ``seconds``, guarded: the tracking, and from the health monitor each
    chamber's delivered fraction (its mean after the warm-up) and any it declared."""
    from ddhcd_rt.control.references import position_reference

    res, node, guard = _closed_loop(params, bus_spec, out / "verify.blf", limits,
                                    gains_path, position_reference(params), seconds,
                                    health=True)
    res["chambers_failed"] = guard.failed
    if node.fraction_samples:
        fs = np.array(node.fraction_samples)
        mean, spread = fs.mean(axis=0), fs.std(axis=0)
        res["chamber_fractions"] = {BANK_NAMES[b]: [round(float(v), 3) for v in mean[b]]
                                    for b in (0, 1)}
        res["chamber_fraction_spread"] = {BANK_NAMES[b]: [round(float(v), 3)
                                                          for v in spread[b]]
                                          for b in (0, 1)}
        h = guard.health
        # a bank whose strokes its sensors do not see (the rod bank's under 0.2 bar
        # transducers: docs/control.md) has no chamber named from its fractions
        seen_by = h.seen()
        seen = [seen_by[BANK_NAMES[b]] for b in (0, 1)]
        res["bank_seen"] = seen_by
        res["stroke_share_se"] = {BANK_NAMES[b]: round(float(h.stroke_se[b]), 3)
                                  for b in (0, 1)}
        outliers = []
        for b in (0, 1):
            if not seen[b]:
                continue
            med = float(np.median(mean[b]))
            for c in range(h.n):
                share = float(mean[b, c]) / med if med > 0 else math.nan
                if abs(share - 1.0) > 0.15:
                    outliers.append({"bank": BANK_NAMES[b], "index": c,
                                     "share_of_median": round(share, 3)})
        res["outliers"] = outliers
    return res
