"""Live status of both nodes from their heartbeat and info frames (CTRL_STATUS, CTRL_INFO,
RIG_STATUS, RIG_INFO): a passive listener, so it works with any rig that sends them and
never disturbs the loop."""

from __future__ import annotations

import time
from typing import Any

import can

from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import MalformedFrame, open_bus

STATE_NAME = {v: k for k, v in proto.STATE.items()}
REASON_NAME = {v: k for k, v in proto.REASON.items()}
RIG_STATE_NAME = {v: k for k, v in proto.RIG_STATE.items()}

REJECTED = tuple(f"rejected.{c}" for c in proto.REJECT_SIGNALS)  # by class
CTRL_FIELDS = ("state", "reason", "uptime_s", "samples", "deadline_misses", "e2e_rejected",
               "sample_timeouts", "holds", "send_errors", "gains_id",
               "failed_piston", "failed_rod", *REJECTED)
PLANNED = tuple(f"planned_age_{a}" for a in range(1, 8))
RIG_FIELDS = ("state", "uptime_s", "samples", "missing_commands", "late_commands",
              "bad_commands", "fresh_commands", *PLANNED, "idled_samples", "rejected_frames",
              "lateness_max_us", "send_errors", *REJECTED)


# info-frame signal -> status field
INFO_FIELDS = {
    proto.CTRL_INFO: {"UptimeS": "uptime_s", "Holds": "holds", "SamplesRun": "samples",
                      "DeadlineMisses": "deadline_misses", "E2ERejected": "e2e_rejected",
                      "SampleTimeouts": "sample_timeouts", "SendErrors": "send_errors"},
    proto.RIG_INFO: {"UptimeS": "uptime_s", "RejectedFrames": "rejected_frames",
                     "Samples": "samples", "MissingCommands": "missing_commands",
                     "LateCommands": "late_commands", "BadCommands": "bad_commands",
                     "LatenessMaxUs": "lateness_max_us", "SendErrors": "send_errors",
                     "FreshCommands": "fresh_commands", "IdledSamples": "idled_samples",
                     **{f"PlannedAge{a}": f"planned_age_{a}" for a in range(1, 8)}},
}
for _fields in INFO_FIELDS.values():
    _fields.update({sig: f"rejected.{c}" for c, sig in proto.REJECT_SIGNALS.items()})


class StatusListener:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.codec = proto.Codec()
        self.nodes: dict[str, dict[str, Any]] = {"controller": {}, "rig": {}}
        self.bad_frames = 0

    def feed(self, msg: can.Message) -> None:
        try:
            d = self.codec.decode(msg)
        except proto.FrameError:
            self.bad_frames += 1
            return
        s, c, r = d.signals, self.nodes["controller"], self.nodes["rig"]
        if d.frame_id == proto.CTRL_STATUS:
            c["state"] = STATE_NAME.get(int(s["State"]), "?")
            c["reason"] = REASON_NAME.get(int(s["Reason"]), "?")
        elif d.frame_id == proto.RIG_STATUS:
            r["state"] = RIG_STATE_NAME.get(int(s["State"]), "?")
        elif d.frame_id in INFO_FIELDS:
            node = c if d.frame_id == proto.CTRL_INFO else r
            for sig, v in s.items():
                if sig in INFO_FIELDS[d.frame_id]:
                    node[INFO_FIELDS[d.frame_id][sig]] = int(v)
            if "GainsId" in s:
                c["gains_id"] = f"{int(s['GainsId']):012x}"
            for sig, key in (("FailedPiston", "failed_piston"), ("FailedRod", "failed_rod")):
                if sig in s:   # the chambers declared failed, by index
                    mask = int(s[sig])
                    c[key] = ",".join(str(i) for i in range(mask.bit_length())
                                      if mask >> i & 1) or "none"

    def complete(self) -> bool:
        return (all(k in self.nodes["controller"] for k in CTRL_FIELDS)
                and all(k in self.nodes["rig"] for k in RIG_FIELDS))

    def listen(self, seconds: float) -> dict[str, Any]:
        """Collect for up to ``seconds`` (less when every field of both nodes came)."""
        for n in self.nodes.values():
            n.clear()
        t_end = time.monotonic() + seconds
        while not self.complete():
            rem = t_end - time.monotonic()
            if rem <= 0:
                break
            try:
                m = self.bus.recv(timeout=rem)
            except MalformedFrame:
                self.bad_frames += 1
                continue
            if m is not None:
                self.feed(m)
        return {k: (dict(v) if v else None) for k, v in self.nodes.items()}


def read_status(bus_spec: str, seconds: float = 1.5) -> dict[str, Any]:
    with open_bus(bus_spec, receive_ids=proto.STATUS_FRAMES) as bus:
        return StatusListener(bus).listen(seconds)


def table(status: dict[str, Any]) -> str:
    keys = list(dict.fromkeys(CTRL_FIELDS + RIG_FIELDS))
    c, r = status.get("controller") or {}, status.get("rig") or {}
    lines = [f"{'':24s} {'controller':>14s} {'rig':>14s}"]
    if not c:
        lines.append(f"{'':24s} {'(no heartbeat)':>14s}")
    for k in keys:
        lines.append(f"{k:24s} {str(c.get(k, '-')):>14s} {str(r.get(k, '-')):>14s}")
    return "\n".join(lines)
