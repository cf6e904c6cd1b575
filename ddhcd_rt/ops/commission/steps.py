"""The steps of ``ddhcd commission``, each against whatever answers on the bus:

- ``listen``: passive; the rig's heartbeat, its frames' E2E, the sample period and the
  shaft speed against the config (a rig at another speed is refused, named);
- ``conformance``: the rig's side of the protocol, for whoever writes its firmware: from
  a recording of its stream, every frame at its cycle, the sample counter and the shaft
  angle advancing as the config says, each E2E counter by one; then, every chamber idle
  (nothing moves), the latch rule: commands withheld on purpose must be answered by the
  newest covering plan with its age, and beyond the plans' reach by idle, as the echo
  says; each check pass or fail with what was seen;
- ``sensors``: every chamber idle for a while, the load standing: each transducer's
  noise, the position sensor's noise and resolution, and each cylinder side's pressure
  against its accumulator's (they read one pressure at rest: their offset);
- ``excite``: the identification experiments, in closed loop: at three operating points
  a multisine on the position reference and one on the rod pressure's (``excitation``),
  recorded for the fit;
- ``verify``: the gains in closed loop on the config's reference, the chamber health
  monitor beside them (each chamber's delivered fraction);

An experiment is played by the controller node itself (``ExperimentNode``: the product's
node with ``law.ScriptedLaw`` in place of the control law) and recorded (python-can's
.blf, both directions); it ends at once in the safe state (all idle) on a limit, a hold
of the node (a dead peer, a bad or late frame), or its time limit, and says which. An
experiment the node's own hold voided (not a limit: the rig's state was within them) is
played again, at most ``retries`` times; each voided attempt's recording is kept beside
the step's, ``NAME.held-N.blf``, and the step's summary lists them (``voided``)."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.errors import CommissionError
from ddhcd_rt.core.timing import BANK_NAMES, IDLE
from ddhcd_rt.ops.commission.law import Limits, LimitWatch, Schedule, ScriptedLaw
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.supervisor import Transition
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import open_bus
from ddhcd_rt.wire.protocol import State

log = logging.getLogger(__name__)

TAIL_SAMPLES = 25   # idle samples after an experiment before the node lets go
START_TIMEOUT_S = 10.0   # how long an experiment waits for the rig's first sample
RETRIES = 2   # how often an experiment voided by a hold of the node is played again

#: the experiments' node thread: (SCHED_FIFO priority or None, CPU or None), as
#: ``ddhcd run --rt-priority N --cpu C`` (``ddhcd commission`` sets it)
REALTIME: list[int | None] = [None, None]


def _run_node(node: Any, out: dict[str, Any]) -> None:
    """The node's loop in this thread, with the real-time settings asked for."""
    prio, cpu = REALTIME
    if prio is not None or cpu is not None:
        from ddhcd_rt.core.rt import realtime_setup

        log.info("real-time: %s", realtime_setup(prio, cpu, lock_memory=False))
    out["summary"] = node.run()


def _play(node: ControllerNode, limit_s: float) -> Any:
    """Run ``node`` in a thread of its own (``_run_node``) until it ends, or stop it
    ``limit_s`` + 30 s on; its summary (None if it never ended)."""
    out: dict[str, Any] = {}
    th = threading.Thread(target=_run_node, args=(node, out), name="commission-node",
                          daemon=True)
    th.start()
    th.join(limit_s + 30.0)
    if th.is_alive():
        node.stop()
        th.join(10.0)
    return out.get("summary")


def _limit_s(seconds: float) -> float:
    """An experiment's time limit (wall s): the rig's start, three times its own length
    (a slow machine), and a margin."""
    return START_TIMEOUT_S + 3.0 * seconds + 5.0


class StepFailed(CommissionError):
    """A step ended before its end: a limit, a hold, no rig (the reason says which)."""


def _no_rig() -> StepFailed:
    """What a step says when its node never ran a sample (``_NoRigWait`` gave up)."""
    return StepFailed("no rig answered on the bus: the controller never ran a sample "
                      f"within {START_TIMEOUT_S:.0f} s (a dead peer, or the wrong bus)")


class _NoRigWait:
    """The loop's turns of an experiment node that never saw its first sample: it stops
    ``START_TIMEOUT_S`` after its loop began (no rig answered) instead of waiting out
    the experiment's whole time limit."""

    def __init__(self) -> None:
        self.t_begin: float | None = None

    def expired(self, now: float, started: bool) -> bool:
        if started:
            return False
        if self.t_begin is None:
            self.t_begin = now
        return now - self.t_begin > START_TIMEOUT_S


class ExperimentNode(ControllerNode):
    """The controller node playing a ``ScriptedLaw``: it stops ``TAIL_SAMPLES`` after the
    law is done (played out, or a limit tripped), and ends the experiment on a hold of
    its own once it has begun (the hold already commanded all idle)."""

    def __init__(self, law: ScriptedLaw, params: Params, bus_spec: str, *,
                 record: str | None, limit_s: float) -> None:
        super().__init__(law, lambda: open_bus(bus_spec, receive_ids=proto.CTRL_RECEIVES),
                         hil=params.hil, sample_period_s=params.ddm.sample_period_s,
                         duration_s=limit_s, record=record)
        self.law = law
        self._tail = 0
        self._wait = _NoRigWait()

    def _periodic(self, now: float) -> None:
        super()._periodic(now)
        if self._wait.expired(now, self.law.k0 is not None):
            self.stop()

    def _on_transition(self, t: Transition) -> None:
        super()._on_transition(t)
        law = self.law
        if t.state is State.HOLD and law.k0 is not None and law.trip is None:
            law.trip = (t.sample, f"the controller held ({t.reason.name}): a dead peer, a "
                                  "bad or late frame; the experiment ended at the hold")
            law.held = t.reason.name

    def on_sample(self, k: int, f: dict, consecutive: bool = True, age_s: float = 0.0,
                  t_in: float | None = None) -> None:
        super().on_sample(k, f, consecutive, age_s, t_in)
        if self.law.done:
            self._tail += 1
            if self._tail >= TAIL_SAMPLES:
                self.stop()


def replayed(play: Callable[[], ScriptedLaw], record: Path | None, retries: int
             ) -> tuple[ScriptedLaw, list[dict[str, Any]]]:
    """``play()`` (an experiment recording to ``record``), again while its trip is a hold
    of the node (``law.held``: a late or bad frame, a dead peer that came back; not a
    limit, which ends the step), at most ``retries`` times: a hold voids the experiment
    (it ended there, idle), not the rig. Each voided attempt's recording is kept as
    ``NAME.held-N.SUFFIX``. The last attempt's law and the voided ones (sample, why,
    recording), in order."""
    voided: list[dict[str, Any]] = []
    while True:
        law = play()
        if law.k0 is None or law.held is None or law.trip is None or len(voided) >= retries:
            return law, voided
        kept = None
        if record is not None and record.exists():
            kept = record.with_name(f"{record.stem}.held-{len(voided) + 1}{record.suffix}")
            record.replace(kept)
        voided.append({"sample": law.trip[0], "why": law.trip[1],
                       "recording": kept.name if kept else None})
        log.warning("the experiment was voided at sample %d (%s): played again (%d of %d)",
                    law.trip[0], law.held, len(voided), retries)


def run_experiment(params: Params, bus_spec: str, schedule: Schedule, length: int,
                   limits: Limits, record: Path | None, retries: int = 0
                   ) -> tuple[ScriptedLaw, list[dict[str, Any]]]:
    """Play ``schedule`` for ``length`` samples on the bus, again after a hold of the
    node (``replayed``, at most ``retries`` times); the law (its trip, the echo) and the
    voided attempts. Raises StepFailed when no rig ran it (a dead peer)."""
    limit_s = _limit_s(length * params.ddm.sample_period_s)

    def play() -> ScriptedLaw:
        law = ScriptedLaw(params, schedule, length, limits)
        node = ExperimentNode(law, params, bus_spec, record=str(record) if record else None,
                              limit_s=limit_s)
        _play(node, limit_s)
        return law

    law, voided = replayed(play, record, retries)
    if law.k0 is None:
        raise _no_rig()
    return law, voided


# -- listen ------------------------------------------------------------------------------
def listen(params: Params, bus_spec: str, seconds: float = 2.0,
           record: Path | None = None) -> dict[str, Any]:
    """Passive: what the rig sends, against the config. ``ok`` False names what differs.
    ``record``: the frames also to this log (the conformance checks read it)."""
    codec = proto.Codec()
    ts, rpm = params.ddm.sample_period_s, params.ddm.speed_rpm
    t_shaft: list[float] = []
    speeds: list[float] = []
    frames: dict[str, int] = {}
    rejected: dict[str, int] = {}
    rig_status = 0
    logger = can.Logger(str(record)) if record is not None else None
    with open_bus(bus_spec) as bus:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            m = bus.recv(timeout=min(left, 0.1))
            if m is None:
                continue
            if logger is not None:
                logger.on_message_received(m)
            if m.is_error_frame:
                continue
            try:
                d = codec.decode(m)
            except proto.FrameError as exc:
                rejected[exc.kind] = rejected.get(exc.kind, 0) + 1
                continue
            frames[d.name] = frames.get(d.name, 0) + 1
            if d.frame_id == proto.SHAFT:
                t_shaft.append(m.timestamp)
                speeds.append(float(d.signals["ShaftSpeed"]))
            elif d.frame_id == proto.RIG_STATUS:
                rig_status += 1
    if logger is not None:
        logger.stop()
    problems = []
    period = float(np.median(np.diff(t_shaft))) if len(t_shaft) > 10 else math.nan
    speed_rpm = float(np.median(speeds)) if speeds else math.nan
    if not t_shaft:
        problems.append("no SHAFT frame: no rig samples on this bus")
    elif not abs(period - ts) <= 0.1 * ts:
        problems.append(f"sample period {period * 1e3:.3f} ms, the config's "
                        f"{ts * 1e3:.3f} ms")
    if t_shaft and not abs(speed_rpm - rpm) <= 0.02 * rpm:
        problems.append(f"shaft at {speed_rpm:.0f} rpm, the config's {rpm:.0f} rpm")
    if not rig_status:
        problems.append("no RIG_STATUS heartbeat")
    if rejected:
        problems.append(f"frames rejected: {rejected}")
    return {"ok": not problems, "problems": problems, "frames": frames,
            "rejected": rejected, "sample_period_ms": round(period * 1e3, 4),
            "shaft_rpm": round(speed_rpm, 1), "rig_heartbeats": rig_status,
            "seconds": seconds}


# -- recordings ---------------------------------------------------------------------------
@dataclass
class Recording:
    """The rig's samples of a recording, decoded: per full sample index k, the
    pressures (Pa), the position (m), what was applied at k-1 (modes), and the
    accumulator readings where one came (Pa)."""

    k: np.ndarray
    p_piston: np.ndarray
    p_rod: np.ndarray
    x: np.ndarray
    applied: np.ndarray          # [n, 2]: modes applied at k - 1 (the echo with k)
    acc: dict[int, tuple[float, float]] = field(default_factory=dict)


def read_recording(path: Path) -> Recording:
    """A commissioning step's .blf, decoded with the DBC (E2E checked): the samples
    complete in it (SHAFT, PRESSURE, POSITION of one sample)."""
    codec = proto.Codec()
    rows: dict[int, dict[str, Any]] = {}
    acc_low: dict[int, tuple[float, float]] = {}
    k_full = None
    with can.LogReader(str(path)) as reader:
        for m in reader:
            if m.is_error_frame or m.arbitration_id not in proto.RIG_TO_CTRL:
                continue
            try:
                d = codec.decode(m)
            except proto.FrameError:
                continue
            s = d.signals
            if d.frame_id == proto.SHAFT:
                k16 = int(s["Sample"])
                k_full = k16 if k_full is None else proto.unwrap_sample(k16, k_full + 1)
                rows.setdefault(k_full, {})
            elif k_full is None:
                continue
            elif d.frame_id == proto.PRESSURE:
                rows[k_full]["p"] = (s["PressurePiston"] * 1e5, s["PressureRod"] * 1e5)
            elif d.frame_id == proto.POSITION:
                rows[k_full]["x"] = s["Position"] * 1e-3
                rows[k_full]["a"] = (proto.WIRE_MODE[int(s["AppliedPiston"])],
                                     proto.WIRE_MODE[int(s["AppliedRod"])])
            elif d.frame_id == proto.ACCUMULATOR:
                acc_low[k_full] = (s["AccPressurePiston"] * 1e5, s["AccPressureRod"] * 1e5)
    ks = sorted(k for k, r in rows.items() if "p" in r and "x" in r)
    if not ks:
        raise StepFailed(f"{path}: no complete rig sample in the recording")
    return Recording(np.array(ks), np.array([rows[k]["p"][0] for k in ks]),
                     np.array([rows[k]["p"][1] for k in ks]),
                     np.array([rows[k]["x"] for k in ks]),
                     np.array([rows[k]["a"] for k in ks]), acc_low)


# -- sensors at rest ------------------------------------------------------------------------
def sensors(params: Params, bus_spec: str, out: Path, limits: Limits,
            seconds: float = 2.0, retries: int = RETRIES) -> dict[str, Any]:
    """Every chamber idle for ``seconds``: the transducers' noise and offsets."""
    n = round(seconds / params.ddm.sample_period_s)
    law, voided = run_experiment(params, bus_spec, lambda i, k: (IDLE, IDLE), n, limits,
                                 out / "sensors.blf", retries)
    rec = read_recording(out / "sensors.blf")
    res = {"samples": int(rec.k.size), "trip": law.trip and law.trip[1], "voided": voided}

    def noise(v: np.ndarray) -> float:
        # about a straight line (the load may settle slowly): the residual's spread
        t = np.arange(v.size)
        fit = np.polyval(np.polyfit(t, v, 1), t)
        return float(np.std(v - fit))

    res["pressure_noise_bar"] = {"piston": round(noise(rec.p_piston) / 1e5, 4),
                                 "rod": round(noise(rec.p_rod) / 1e5, 4)}
    res["position_noise_um"] = round(noise(rec.x) * 1e6, 3)
    steps = np.abs(np.diff(rec.x))
    steps = steps[steps > 1e-9]
    res["position_resolution_um"] = round(float(steps.min()) * 1e6, 3) if steps.size else None
    if rec.acc:
        ka = np.array(sorted(rec.acc))
        a = np.array([rec.acc[k] for k in ka])
        idx = np.searchsorted(rec.k, ka)
        ok = (idx < rec.k.size) & (rec.k[np.minimum(idx, rec.k.size - 1)] == ka)
        side = np.column_stack([rec.p_piston, rec.p_rod])[idx[ok]]
        d = (side - a[ok]).mean(axis=0) / 1e5
        res["side_minus_accumulator_bar"] = {"piston": round(float(d[0]), 4),
                                             "rod": round(float(d[1]), 4)}
        res["accumulator_noise_bar"] = {"piston": round(noise(a[:, 0]) / 1e5, 4),
                                        "rod": round(noise(a[:, 1]) / 1e5, 4)}
    res["rest"] = {"position_mm": round(float(rec.x.mean()) * 1e3, 3),
                   "pressure_piston_bar": round(float(rec.p_piston.mean()) / 1e5, 3),
                   "pressure_rod_bar": round(float(rec.p_rod.mean()) / 1e5, 3)}
    return res


# -- conformance ----------------------------------------------------------------------------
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
    # each sample's three frames, SHAFT first, then PRESSURE, then POSITION
    want = [proto.SHAFT, proto.PRESSURE, proto.POSITION]
    triples = [order[i:i + 3] for i in range(0, len(order) - 2, 3)]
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
    limit_s = _limit_s(length * params.ddm.sample_period_s)
    record = out / "conformance.blf"

    def play() -> ScriptedLaw:
        law = ScriptedLaw(params, lambda i, k: (IDLE, IDLE), length, limits)
        node = ConformanceNode(law, params, bus_spec, record=str(record), limit_s=limit_s,
                               withhold=withhold)
        _play(node, limit_s)
        return law

    law, voided = replayed(play, record, retries)
    if law.k0 is None:
        raise _no_rig()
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
    applied as ``prev``: the newest plan, one sample older each time, while one covers
    the sample (ages under ``h``), then idle. A run after a sample that was itself on a
    plan (a command of this tool that came late: the machine's) starts from that age."""
    if prev is None:
        return None
    src, age = prev
    if src not in ("fresh", "planned"):
        return [("idled", 0)] * n
    base = 0 if src == "fresh" else age
    return [("planned", base + j + 1) if base + j + 1 < h else ("idled", 0) for j in range(n)]


def latch_verdict(echo: dict[int, tuple[str, int]], k0: int, runs: list[tuple[int, int]],
                  h: int, length: int, t_of: dict[int, float] | None = None,
                  status: list[tuple[float, int, int]] | None = None
                  ) -> list[dict[str, Any]]:
    """The latch checks from the rig's echo (sample -> (source, age)) of an experiment
    that began at sample ``k0`` and withheld the commands of ``runs``; with the samples'
    times and the rig's RIG_STATUS counters (time, late, missing), the check that every
    sent command it did not apply fresh it counted as late or missing."""
    withhold = {i0 + j for i0, n in runs for j in range(n)}
    res = []
    for i0, n in runs:
        want = _after(echo.get(k0 + i0 - 1), n, h)
        seen = [echo.get(k0 + i0 + j) for j in range(n)]
        # an idled sample's age is not defined: only its source counts
        ok = want is not None and all(
            s is not None and s[0] == w[0] and (w[0] == "idled" or s[1] == w[1])
            for s, w in zip(seen, want, strict=True))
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


# -- verify: the gains in closed loop -------------------------------------------------------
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
        self._wait = _NoRigWait()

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


def _closed_loop(params: Params, bus_spec: str, record: Path, limits: Limits,
                 gains_path: str | None, reference: Any, seconds: float, health: bool
                 ) -> tuple[dict[str, Any], VerifyNode, Any]:
    """The gains (the shipped ones unless given) in closed loop on ``reference`` for
    ``seconds``, guarded, recorded to ``record``; with ``health``, the chamber health
    monitor beside the law (detect only). The summary (tracking, holds by reason), the
    node and the monitor (None without)."""
    from ddhcd_rt.control.feedforward import fit_reference
    from ddhcd_rt.control.gains import default_gains_path, load
    from ddhcd_rt.control.health import ChamberGuard
    from ddhcd_rt.control.law import Controller
    from ddhcd_rt.control.references import delayed

    gains = load(gains_path or default_gains_path(), params.fingerprint(),
                 params.ddm.sample_period_s)
    # the rig's sample clock has run since it started, and the reference is a function
    # of the sample's time: it is started at the first sample the loop runs on (the
    # sine's fade-in, not mid-way: ``VerifyNode`` sets the start when that sample comes)
    ref = delayed(reference, 0.0)
    fit_reference(params, ref)   # what it asks of the banks, checked as for ddhcd run
    rod = None
    if getattr(reference, "p_rod", None) is not None:
        # the rod pressure's reference moves with the position's, from the same start
        p0 = reference.p_rod

        def rod(t: float) -> tuple[float, float]:
            return reference.rod(t - ref.t0) if t >= ref.t0 else (p0, 0.0)

    ctl = Controller(gains, params.ddm.chambers_per_bank, ref,
                     params.control.rod_pressure_reference_pa, params.ddm.sample_period_s,
                     rod_reference=rod)
    guard = ChamberGuard(ctl, params, isolate=False) if health else None
    n = round(seconds / params.ddm.sample_period_s)
    limit_s = _limit_s(seconds)
    node = VerifyNode(ctl, params, bus_spec, guard=guard, limits=limits, run_samples=n,
                      record=str(record), limit_s=limit_s, reference=ref)
    summary = _play(node, limit_s)
    if node.k_first is None:
        raise _no_rig()
    res: dict[str, Any] = {"gains_id": gains.id, "seconds": seconds,
                           "trip": node.trip and node.trip[1], "first_sample": node.k_first}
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
