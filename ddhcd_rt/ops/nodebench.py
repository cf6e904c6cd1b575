"""The controller node's own time, in process: the rig's frames of each sample decoded,
assembled, the law stepped and planned, the command encoded and sent, on python-can's
``virtual`` bus (no sockets, no other process). What ``ddhcd bench`` prints beside the law's
step, and the profile in docs/protocol.md.

``sleep_s`` sleeps between samples as the real loop does between a command and the next
sample: on a machine whose idle CPU loses its caches (a VM guest on a shared host), the
first microseconds after a wake-up run several times slower, and this shows how much.
"""

from __future__ import annotations

import cProfile
import io
import math
import pstats
import time
import uuid
from dataclasses import replace
from typing import Any

import can
import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.gains import GainSet
from ddhcd_rt.core.stats import percentiles
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.wire import protocol as proto


class _Rig:
    """The rig's three frames of each sample, reporting as applied what the node sent."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.codec, self.alive, self.rng = proto.Codec(), proto.AliveCounters(), rng

    def frames(self, k: int, applied: tuple[int, int, str, int]) -> list[can.Message]:
        c, a, n = self.codec, self.alive, self.rng.normal(size=3)
        out = [c.shaft(k, (k * 0.157) % (2 * math.pi), 157.08, a.next(proto.SHAFT)),
               c.pressure(k, 46.8e5 + 0.2e5 * n[0], 30e5 + 0.2e5 * n[1],
                          a.next(proto.PRESSURE)),
               c.position(k, 0.1 + 1e-4 * n[2], a.next(proto.POSITION), applied)]
        return out


def _node(params: Params, gains: GainSet) -> tuple[ControllerNode, can.BusABC]:
    bus = can.Bus(interface="virtual", channel=f"bench-{uuid.uuid4().hex[:8]}")
    node = ControllerNode(make_controller(params, gains, None), bus,
                          hil=replace(params.hil, idled_hold=10**9),
                          sample_period_s=params.ddm.sample_period_s)
    node.warm_up()
    node.on_ready()
    return node, bus


def _run(node: ControllerNode, rig: _Rig, k0: int, n: int, sleep_s: float,
         prof: cProfile.Profile | None = None) -> np.ndarray:
    """n samples from k0; the node's time per sample (us), last frame in -> command out;
    ``prof`` profiles the node's part only (not the rig's frames made here)."""
    out = np.empty(n)
    applied = (0, 0, "fresh", 0)
    for i in range(n):
        k = k0 + i
        frames = rig.frames(k, applied)
        if sleep_s:
            time.sleep(sleep_s)
        now = time.time()
        for m in frames:
            m.timestamp = now
        before = node.books.samples_run
        if prof is not None:
            prof.enable()
        for m in frames:
            node.on_frame(m)
        if prof is not None:
            prof.disable()
        assert node.books.samples_run == before + 1 or k < 3, "the node did not decide"
        out[i] = node.books.compute_us[-1] if node.books.compute_us else math.nan
        d = node.books.decisions[-1] if node.books.decisions else (k + 1, 0, 0)
        applied = (d[1], d[2], "fresh", 0)
    return out


def node_time(params: Params, gains: GainSet, samples: int = 5000,
              sleep_s: float = 0.0) -> dict[str, float]:
    """p50/p99/max (us) of the node's time per sample over ``samples`` samples, after 500
    to warm up; ``sleep_s`` between samples (see the module's docstring)."""
    node, bus = _node(params, gains)
    rig = _Rig(np.random.default_rng(1))
    try:
        _run(node, rig, 0, 500, 0.0)
        return percentiles(_run(node, rig, 500, samples, sleep_s))
    finally:
        bus.shutdown()


def profile(params: Params, gains: GainSet, samples: int = 5000, top: int = 25) -> str:
    """The node path under cProfile: the ``top`` functions by their own time, as text."""
    node, bus = _node(params, gains)
    rig = _Rig(np.random.default_rng(1))
    try:
        _run(node, rig, 0, 500, 0.0)
        prof = cProfile.Profile()
        _run(node, rig, 500, samples, 0.0, prof)
    finally:
        bus.shutdown()
    buf = io.StringIO()
    st = pstats.Stats(prof, stream=buf).strip_dirs().sort_stats("tottime")
    st.print_stats(top)
    return buf.getvalue()


#: the compiled law's step and plan together, p99 in process (us): issue #27's target
LAW_TARGET_US = 10.0


def law_time(params: Params, gains: GainSet, samples: int = 20000,
             law: str = "auto") -> dict[str, Any]:
    """The law alone (``law``: as ``ddhcd run --law``): step and plan (the horizon of the
    config), and the two together, p50/p99 (us); which law it was."""
    from ddhcd_rt.control.law import Sample

    ctl = make_controller(params, gains, None, law=law)
    rng = np.random.default_rng(1)
    base = np.array([46.8e5, 30e5, 0.1])
    noise = rng.normal(0, 1, (samples, 3)) * np.array([0.2e5, 0.2e5, 1e-4])
    step, plan = np.empty(samples), np.empty(samples)
    h = params.hil.plan_horizon
    for k in range(samples):
        s = Sample(k, *(base + noise[k]))
        t0 = time.perf_counter_ns()
        ctl.step(s)
        t1 = time.perf_counter_ns()
        ctl.plan(h)
        t2 = time.perf_counter_ns()
        ctl.prefetch(k + 1 + h)  # after the command, as the node does: not the law's time
        step[k], plan[k] = (t1 - t0) / 1e3, (t2 - t1) / 1e3
    warm = min(500, samples // 10)  # the first steps warm the caches: not counted
    return {"law": ctl.law, "samples": samples - warm, "step_us": percentiles(step[warm:]),
            "plan_us": percentiles(plan[warm:]),
            "step_plan_us": percentiles(step[warm:] + plan[warm:]), "horizon": h}
