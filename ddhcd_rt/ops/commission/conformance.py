"""The ``conformance`` step of ``ddhcd commission``: the rig's side of the protocol, for
whoever writes its firmware. From a recording of its stream (``listen.blf``): every
frame at its cycle, the sample counter and the shaft angle advancing as the config
says, each E2E counter by one. Then, every chamber idle (nothing moves), the latch rule:
commands withheld on purpose must be answered by the newest covering plan with its age,
and beyond the plans' reach by idle, as the echo says. Each check pass or fail with
what was seen."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.timing import IDLE
from ddhcd_rt.ops.commission.experiment import (
    RETRIES,
    ExperimentNode,
    StepFailed,
    run_experiment,
)
from ddhcd_rt.ops.commission.law import Limits
from ddhcd_rt.ops.commission.steps import listen
from ddhcd_rt.wire import protocol as proto


def _check(name: str, ok: bool, seen: str) -> dict[str, Any]:
    return {"check": name, "pass": bool(ok), "seen": seen}


def stream_checks(params: Params, path: Path) -> list[dict[str, Any]]:
    """The rig's stream in a recording against the DBC and the config: each check with
    what was seen."""
    codec = proto.Codec()
    ts = params.ddm.sample_period_s
    step_deg = 360.0 * params.ddm.speed_rpm / 60.0 * ts
    by_id: dict[int, list[tuple[float, dict[str, Any]]]] = {}
    order: list[tuple[int, int]] = []     # (sample low byte, frame id) in arrival order
    bad = 0
    with can.LogReader(str(path)) as reader:
        for m in reader:
            if m.is_error_frame or m.arbitration_id not in proto.RIG_TO_CTRL + (
                    proto.RIG_STATUS, proto.RIG_INFO):
                continue
            try:
                d = codec.decode(m)
            except proto.FrameError:
                bad += 1
                continue
            by_id.setdefault(d.frame_id, []).append((m.timestamp, d.signals))
            if d.frame_id in (proto.SHAFT, proto.PRESSURE, proto.POSITION):
                low = int(d.signals["Sample"]) & 0xFF if d.frame_id == proto.SHAFT else int(
                    d.signals["SampleLow"])
                order.append((low, d.frame_id))
    out = [_check("every frame decodes (DBC, E2E CRC)", bad == 0, f"{bad} rejected")]
    shaft = by_id.get(proto.SHAFT, [])
    if len(shaft) < 10:
        return [*out, _check("a stream of samples", False, f"{len(shaft)} SHAFT frames")]
    ks = np.array([int(s["Sample"]) for _, s in shaft])
    dk = np.diff(ks) & 0xFFFF
    out.append(_check("the sample counter advances by one", bool(np.all(dk == 1)),
                      f"steps {sorted(set(dk.tolist()))[:5]}"))
    ang = np.array([float(s["ShaftAngle"]) for _, s in shaft])
    da = (np.diff(ang) + 360.0) % 360.0
    out.append(_check(f"the shaft angle advances {step_deg:g} deg a sample",
                      bool(np.all(np.abs(da - step_deg) < 0.05)),
                      f"{da.min():.3f}..{da.max():.3f} deg"))
    # each sample's three frames, SHAFT first, then PRESSURE, then POSITION; from the
    # recording's first SHAFT (the listener may have begun while a sample was on the bus)
    want = [proto.SHAFT, proto.PRESSURE, proto.POSITION]
    first = next((i for i, (_, f) in enumerate(order) if f == proto.SHAFT), len(order))
    seq = order[first:]
    triples = [seq[i:i + 3] for i in range(0, len(seq) - 2, 3)]
    good = sum(1 for t in triples if [f for _, f in t] == want and len({lo for lo, _ in t}) == 1)
    out.append(_check("each sample: SHAFT, PRESSURE, POSITION of that sample, in order",
                      good == len(triples), f"{good} of {len(triples)}"))
    for fid in sorted(codec.e2e_ids):
        rows = by_id.get(fid, [])
        if len(rows) < 3 or fid not in proto.RIG_TO_CTRL:
            continue
        c = np.array([int(s["E2E_Counter"]) for _, s in rows])
        dc = np.diff(c) % 16
        out.append(_check(f"{codec.db.get_message_by_frame_id(fid).name}: E2E counter by "
                          "one", bool(np.all(dc == 1)), f"steps {sorted(set(dc.tolist()))}"))
    for fid in (proto.ACCUMULATOR, proto.RIG_STATUS, proto.RIG_INFO):
        rows = by_id.get(fid, [])
        name = codec.db.get_message_by_frame_id(fid).name
        want_s = codec.every_samples(fid, ts) * ts if fid == proto.ACCUMULATOR \
            else codec.cycle_s(fid)
        if len(rows) < 3:
            out.append(_check(f"{name} every {want_s * 1e3:g} ms", False,
                              f"{len(rows)} frames"))
            continue
        per = float(np.median(np.diff([t for t, _ in rows])))
        out.append(_check(f"{name} every {want_s * 1e3:g} ms", abs(per - want_s) <= 0.2 * want_s,
                          f"{per * 1e3:.2f} ms"))
    return out


class ConformanceNode(ExperimentNode):
    """The experiment node, withholding on purpose the commands of the samples in
    ``withhold`` (indices in the experiment): the rig must cover them with its plans."""

    def __init__(self, *a: Any, withhold: set[int], **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.withhold = withhold
        self.withheld: list[int] = []

    def _cmd(self, k: int, modes_p: list[int], modes_r: list[int]) -> None:
        k0 = self.law.k0
        if k0 is not None and k - k0 in self.withhold:
            self.withheld.append(k)
            return
        super()._cmd(k, modes_p, modes_r)


#: the withheld runs of the latch check: (first index, length); h the plans' reach
def latch_runs(h: int) -> list[tuple[int, int]]:
    return [(50, 1), (100, 3), (150, h - 1), (220, h + 1)]


def latch_checks(params: Params, bus_spec: str, out: Path, limits: Limits,
                 retries: int = RETRIES) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Every chamber idle (nothing moves); commands withheld in runs of 1, 3, h - 1 and
    h + 1 samples: the echo must say planned with ages 1, 2, ... within the plans' reach
    and idled beyond it; every command sent in time, fresh. The checks, and the attempts
    a hold of the node voided (``replayed``)."""
    h = params.hil.plan_horizon
    runs = latch_runs(h)
    withhold = {i0 + j for i0, n in runs for j in range(n)}
    length = runs[-1][0] + runs[-1][1] + 60
    law, voided = run_experiment(params, bus_spec, lambda i, k: (IDLE, IDLE), length,
                                 limits, out / "conformance.blf", retries,
                                 node=ConformanceNode, withhold=withhold)
    if law.trip is not None:
        raise StepFailed(f"conformance: stopped: {law.trip[1]} (sample {law.trip[0]})")
    echo = {}   # sample -> (source, age), from the rig's POSITION of the sample after
    t_of: dict[int, float] = {}    # sample -> its SHAFT's time
    status: list[tuple[float, int, int]] = []   # RIG_STATUS: (time, late, missing)
    codec = proto.Codec()
    k_full = None
    with can.LogReader(str(out / "conformance.blf")) as reader:
        for m in reader:
            if m.arbitration_id not in (proto.SHAFT, proto.POSITION, proto.RIG_STATUS):
                continue
            try:
                d = codec.decode(m)
            except proto.FrameError:
                continue
            if d.frame_id == proto.RIG_STATUS:
                status.append((m.timestamp, int(d.signals["LateCommands"]),
                               int(d.signals["MissingCommands"])))
            elif d.frame_id == proto.SHAFT:
                k16 = int(d.signals["Sample"])
                k_full = k16 if k_full is None else proto.unwrap_sample(k16, k_full + 1)
                t_of[k_full] = m.timestamp
            elif k_full is not None:
                echo[k_full - 1] = (proto.SOURCE_NAME.get(int(d.signals["AppliedSource"]),
                                                          "?"), int(d.signals["AppliedAge"]))
    return latch_verdict(echo, law.k0, runs, h, length, t_of, status), voided


def _after(prev: tuple[str, int] | None, n: int, h: int) -> list[tuple[str, int]] | None:
    """What the latch rule applies at ``n`` samples without a command after one the rig
    applied as ``prev`` when no late command arrives meanwhile: the newest plan, one
    sample older each time, while one covers the sample (ages under ``h``), then idle. A
    run after a sample that was itself on a plan (a command of this tool that came late:
    the machine's) starts from that age."""
    if prev is None:
        return None
    src, age = prev
    if src not in ("fresh", "planned"):
        return [("idled", 0)] * n
    base = 0 if src == "fresh" else age
    return [("planned", base + j + 1) if base + j + 1 < h else ("idled", 0) for j in range(n)]


def _run_conforms(prev: tuple[str, int] | None, seen: list[tuple[str, int] | None],
                  k_first: int, h: int, sent: set[int]) -> bool:
    """Whether the rig's echo ``seen`` of the withheld samples from ``k_first`` on keeps
    the latch rule after it applied ``prev`` at the sample before: each sample from the
    newest plan that had reached the rig, aged by its distance, while one covers it; idle
    only when the plan it was on ran out. The newest plan is the last one applied unless
    a command of this tool that came late (sent, in ``sent``, for a sample before the
    run, and kept for its plan as the rule says) reached the rig meanwhile: its plan is
    then the newest, never an older one. With the sample before the run applied fresh
    this is exactly ``_after``."""
    if prev is None:
        return False
    # the plan the rig was on (its command's sample), None if it was on none
    src: int | None = {"fresh": k_first - 1, "planned": k_first - 1 - prev[1]}.get(prev[0])
    for j, e in enumerate(seen):
        k = k_first + j
        if e is None:
            return False
        if e[0] == "planned":
            c = k - e[1]
            if not (1 <= e[1] < h and c < k_first and c in sent
                    and (src is None or c >= src)):
                return False
            src = c
        elif e[0] != "idled" or (src is not None and k - src < h):
            return False
    return True


def latch_verdict(echo: dict[int, tuple[str, int]], k0: int, runs: list[tuple[int, int]],
                  h: int, length: int, t_of: dict[int, float] | None = None,
                  status: list[tuple[float, int, int]] | None = None
                  ) -> list[dict[str, Any]]:
    """The latch checks from the rig's echo (sample -> (source, age)) of an experiment
    that began at sample ``k0`` and withheld the commands of ``runs``; with the samples'
    times and the rig's RIG_STATUS counters (time, late, missing), the check that every
    sent command it did not apply fresh it counted as late or missing."""
    withhold = {i0 + j for i0, n in runs for j in range(n)}
    sent_all = {k0 + i for i in range(length) if i not in withhold}
    res = []
    for i0, n in runs:
        prev = echo.get(k0 + i0 - 1)
        want = _after(prev, n, h)
        seen = [echo.get(k0 + i0 + j) for j in range(n)]
        ok = _run_conforms(prev, seen, k0 + i0, h, sent_all)
        res.append(_check(f"{n} command(s) withheld: the newest plan, aged by one a sample"
                          + (", then idle" if n >= h else ""),
                          ok, ", ".join(f"{s[0]} {s[1]}" if s else "nothing" for s in seen)
                          + ("" if want is None or ok else
                             f" (want {', '.join(f'{w[0]} {w[1]}' for w in want)})")))
    sent = [k0 + i for i in range(length) if i not in withhold and k0 + i in echo]
    fresh = [k for k in sent if echo[k] == ("fresh", 0)]
    if t_of is not None and status is not None and len(status) >= 2:
        # between the first and the last heartbeat of the experiment: a sent command the
        # rig did not apply fresh came late (this tool's: the machine's), and the rig
        # counted it (late or missing), as it counts the withheld ones
        t0, late0, miss0 = status[0]
        t1, late1, miss1 = status[-1]
        inside = [k for k in sent if t0 < t_of.get(k + 1, -1.0) <= t1]
        stale = sum(1 for k in inside if echo[k] != ("fresh", 0))
        held = sum(1 for i in withhold if t0 < t_of.get(k0 + i + 1, -1.0) <= t1)
        counted = (late1 - late0) + (miss1 - miss0)
        res.append(_check("a command not applied fresh is counted late or missing",
                          stale + held <= counted,
                          f"{stale} sent and not fresh + {held} withheld; the rig counted "
                          f"{counted} ({late1 - late0} late, {miss1 - miss0} missing)"))
    res.append(_check("commands in time are applied fresh (most: the others came late)",
                      len(fresh) >= 0.5 * len(sent), f"{len(fresh)} of {len(sent)} fresh"))
    return res


def conformance(params: Params, bus_spec: str, out: Path, limits: Limits,
                seconds: float = 2.0, retries: int = RETRIES) -> dict[str, Any]:
    """The stream checks on ``listen.blf`` (recorded now if listen did not run), then
    the latch checks; ``ok`` when every check passes."""
    rec = out / "listen.blf"
    if not rec.exists():
        listen(params, bus_spec, seconds, record=rec)
    latch, voided = latch_checks(params, bus_spec, out, limits, retries)
    checks = stream_checks(params, rec) + latch
    return {"ok": all(c["pass"] for c in checks), "checks": checks,
            "failed": [c["check"] for c in checks if not c["pass"]], "voided": voided}
