"""The passive steps of ``ddhcd commission`` (the others: ``conformance``,
``closed_loop``), each against whatever answers on the bus:

- ``listen``: passive; the rig's heartbeat, its frames' E2E, the sample period and the
  shaft speed against the config (a rig at another speed is refused, named);
- ``sensors``: every chamber idle for a while, the load standing: each transducer's
  noise, the position sensor's noise and resolution, and each cylinder side's pressure
  against its accumulator's (they read one pressure at rest: their offset)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.timing import IDLE
from ddhcd_rt.ops.commission.experiment import (
    RETRIES,
    in_realtime_thread,
    read_recording,
    run_experiment,
)
from ddhcd_rt.ops.commission.law import Limits
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import open_bus


# -- listen ------------------------------------------------------------------------------
def listen(params: Params, bus_spec: str, seconds: float = 2.0,
           record: Path | None = None) -> dict[str, Any]:
    """Passive: what the rig sends, against the config. ``ok`` False names what differs.
    ``record``: the frames also to this log (the conformance checks read it). The
    listener runs with the real-time settings of the experiments: one the machine stalls
    loses frames from its socket's buffer, and a gap in the recording would be blamed on
    the rig."""
    codec = proto.Codec()
    ts, rpm = params.ddm.sample_period_s, params.ddm.speed_rpm
    t_shaft: list[float] = []
    speeds: list[float] = []
    frames: dict[str, int] = {}
    rejected: dict[str, int] = {}
    status = [0]   # RIG_STATUS frames

    def take() -> None:
        logger = can.Logger(str(record)) if record is not None else None
        try:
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
                        status[0] += 1
        finally:
            if logger is not None:
                logger.stop()

    in_realtime_thread(take, "commission-listen")
    rig_status = status[0]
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
