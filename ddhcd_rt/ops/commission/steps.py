"""The steps of ``ddhcd commission``, each against whatever answers on the bus:

- ``listen``: passive; the rig's heartbeat, its frames' E2E, the sample period and the
  shaft speed against the config (a rig at another speed is refused, named);
- ``sensors``: every chamber idle for a while, the load standing: each transducer's
  noise, the position sensor's noise and resolution, and each cylinder side's pressure
  against its accumulator's (they read one pressure at rest: their offset);

An experiment is played by the controller node itself (``ExperimentNode``: the product's
node with ``law.ScriptedLaw`` in place of the control law) and recorded (python-can's
.blf, both directions); it ends at once in the safe state (all idle) on a limit, a hold
of the node (a dead peer, a bad or late frame), or its time limit, and says which."""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.errors import CommissionError
from ddhcd_rt.core.timing import IDLE
from ddhcd_rt.ops.commission.law import Limits, Schedule, ScriptedLaw
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.supervisor import Transition
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import open_bus
from ddhcd_rt.wire.protocol import State

log = logging.getLogger(__name__)

TAIL_SAMPLES = 25   # idle samples after an experiment before the node lets go


class StepFailed(CommissionError):
    """A step ended before its end: a limit, a hold, no rig (the reason says which)."""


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
        self.finished = threading.Event()
        self._tail = 0

    def _on_transition(self, t: Transition) -> None:
        super()._on_transition(t)
        law = self.law
        if t.state is State.HOLD and law.k0 is not None and law.trip is None:
            law.trip = (t.sample, f"the controller held ({t.reason.name}): a dead peer, a "
                                  "bad or late frame; the experiment ended at the hold")

    def on_sample(self, k: int, f: dict, consecutive: bool = True, age_s: float = 0.0,
                  t_in: float | None = None) -> None:
        super().on_sample(k, f, consecutive, age_s, t_in)
        if self.law.done:
            self._tail += 1
            if self._tail >= TAIL_SAMPLES:
                self.finished.set()
                self.stop()


def run_experiment(params: Params, bus_spec: str, schedule: Schedule, length: int,
                   limits: Limits, record: Path | None, start_timeout_s: float = 10.0
                   ) -> tuple[ScriptedLaw, dict[str, Any]]:
    """Play ``schedule`` for ``length`` samples on the bus; the law (its trip, the echo)
    and the node's summary. Raises StepFailed when no rig ran it (a dead peer)."""
    law = ScriptedLaw(params, schedule, length, limits)
    limit_s = start_timeout_s + length * params.ddm.sample_period_s * 3 + 5.0
    node = ExperimentNode(law, params, bus_spec, record=str(record) if record else None,
                          limit_s=limit_s)
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.setdefault("summary", node.run()),
                          name="commission-node", daemon=True)
    th.start()
    th.join(limit_s + 30.0)
    if th.is_alive():
        node.stop()
        th.join(10.0)
    summary = out.get("summary")
    s = summary.as_dict() if hasattr(summary, "as_dict") else {}
    if law.k0 is None:
        raise StepFailed("no rig answered on the bus: the controller never ran a sample "
                         f"within {limit_s:.0f} s (a dead peer, or the wrong bus)")
    return law, s


# -- listen ------------------------------------------------------------------------------
def listen(params: Params, bus_spec: str, seconds: float = 2.0) -> dict[str, Any]:
    """Passive: what the rig sends, against the config. ``ok`` False names what differs."""
    codec = proto.Codec()
    ts, rpm = params.ddm.sample_period_s, params.ddm.speed_rpm
    t_shaft: list[float] = []
    speeds: list[float] = []
    frames: dict[str, int] = {}
    rejected: dict[str, int] = {}
    rig_status = 0
    with open_bus(bus_spec) as bus:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            m = bus.recv(timeout=min(left, 0.1))
            if m is None or m.is_error_frame:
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
                k_full = k16 if k_full is None else k_full + ((k16 - k_full) & 0xFFFF)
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
            seconds: float = 2.0) -> dict[str, Any]:
    """Every chamber idle for ``seconds``: the transducers' noise and offsets."""
    n = round(seconds / params.ddm.sample_period_s)
    law, _ = run_experiment(params, bus_spec, lambda i, k: (IDLE, IDLE), n, limits,
                            out / "sensors.blf")
    rec = read_recording(out / "sensors.blf")
    res = {"samples": int(rec.k.size), "trip": law.trip and law.trip[1]}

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
