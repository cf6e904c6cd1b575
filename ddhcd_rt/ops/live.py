"""The live view: a passive listener on the bus that decodes every frame with the DBC and
serves the signals to the Foxglove app over the Foxglove SDK's WebSocket server, and
records them to MCAP (``ddhcd live``). A separate process: it never runs inside
``ddhcd run`` and sends nothing, so the loop does not know it is there.

Topics (JSON, one schema each, built from the DBC so a Plot panel shows a field as it is):

- ``/ddhcd/<FRAME>``: every decoded frame, its signals in the DBC's units (mm, bar, rad,
  rad/s); a signal with a value table also as ``<Signal>_name`` (``State_name: "RUN"``);
  the E2E fields left out; the multiplexed INFO frames carry their group's signals.
- ``/ddhcd/tracking``: per logged sample, the rig's position next to the reference the
  controller held it against (CTRL_LOG) and their difference, mm.
- ``/ddhcd/applied``: per sample, what the rig applied (POSITION of the next sample): the
  modes of both banks as -1/0/+1 (motor/idle/pump) and the source (fresh/planned/idled).
- ``/ddhcd/rejected``: frames the listener could not decode, by class (a count each).
- ``/ddhcd/chambers``: the chambers the controller's health monitor declared failed
  (CTRL_INFO group 7), by bank and named (``failed: "piston 3"``, or ``"none"``).

Message times are the frames' receive times (the bus's timestamps), in ns.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from typing import Any

import can

from ddhcd_rt.core.errors import UsageError
from ddhcd_rt.wire import protocol as proto

log = logging.getLogger(__name__)

E2E_FIELDS = ("E2E_CRC", "E2E_Counter")


def frame_schemas(codec: proto.Codec) -> dict[str, dict[str, Any]]:
    """A JSON schema per DBC frame: each signal a number (an integer where the DBC scales
    by whole steps from 0), described with its unit; a value-table signal also as a
    string ``<name>_name``."""
    out: dict[str, dict[str, Any]] = {}
    for m in codec.db.messages:
        props: dict[str, Any] = {}
        for s in m.signals:
            if s.name in E2E_FIELDS:
                continue
            whole = float(s.scale) == 1.0 and float(s.offset) == 0.0
            props[s.name] = {"type": "integer" if whole else "number",
                             "description": f"{s.name} [{s.unit}]" if s.unit else s.name}
            if s.choices:
                props[f"{s.name}_name"] = {"type": "string",
                                           "enum": sorted({str(v) for v in s.choices.values()})}
        out[m.name] = {"type": "object", "title": f"ddhcd.{m.name}", "properties": props}
    return out


TRACKING_SCHEMA = {"type": "object", "title": "ddhcd.tracking", "properties": {
    "sample": {"type": "integer"}, "position_mm": {"type": "number"},
    "reference_mm": {"type": "number"}, "error_mm": {"type": "number"}}}
APPLIED_SCHEMA = {"type": "object", "title": "ddhcd.applied", "properties": {
    "sample": {"type": "integer"}, "mode_piston": {"type": "integer"},
    "mode_rod": {"type": "integer"}, "source": {"type": "string"},
    "age": {"type": "integer"}}}
CHAMBERS_SCHEMA = {"type": "object", "title": "ddhcd.chambers", "properties": {
    "failed": {"type": "string"}, "count": {"type": "integer"},
    "failed_piston": {"type": "array", "items": {"type": "integer"}},
    "failed_rod": {"type": "array", "items": {"type": "integer"}}}}
REJECTED_SCHEMA = {"type": "object", "title": "ddhcd.rejected",
                   "properties": {c: {"type": "integer"} for c in proto.REJECT_SIGNALS}}


class LiveDecoder:
    """Frames in, (topic, message, time in ns) out: the pure part of the live view, so it
    is tested without a server. ``publish(topic, msg, t_ns)`` is called for each."""

    def __init__(self, publish: Callable[[str, dict[str, Any], int], None],
                 codec: proto.Codec | None = None) -> None:
        self.codec = codec or proto.Codec()
        self.publish = publish
        self.choices = {m.name: {s.name: s.choices for s in m.signals if s.choices}
                        for m in self.codec.db.messages}
        self.rejected: Counter[str] = Counter()
        self.frames: Counter[str] = Counter()
        self._sample_of_shaft: int | None = None  # the 16-bit sample of the newest SHAFT
        self._refs: dict[int, float] = {}        # sample -> reference (mm), from CTRL_LOG
        self._pos: dict[int, float] = {}         # sample -> position (mm), from POSITION

    def feed(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        try:
            d = self.codec.decode(msg)
        except proto.FrameError as exc:
            self.rejected[exc.kind] += 1
            self.publish("/ddhcd/rejected", dict(self.rejected), _ns(msg))
            return
        self.frames[d.name] += 1
        t = _ns(msg)
        body: dict[str, Any] = {k: v for k, v in d.signals.items() if k not in E2E_FIELDS}
        for sig, table in self.choices[d.name].items():
            if sig in body:
                body[f"{sig}_name"] = str(table.get(int(body[sig]), int(body[sig])))
        self.publish(f"/ddhcd/{d.name}", body, t)
        if d.frame_id == proto.SHAFT:
            self._sample_of_shaft = int(d.signals["Sample"])
        elif d.frame_id == proto.POSITION:
            self._on_position(d, t)
        elif d.frame_id == proto.CTRL_INFO and "FailedPiston" in d.signals:
            self._on_failed(d, t)
        elif d.frame_id == proto.CTRL_LOG:
            # logged with the decision for sample k + 1, the reference the controller
            # held the measurement of sample k against (its own tracking error)
            k = (int(d.signals["Sample"]) - 1) & 0xFFFF
            self._refs[k] = float(d.signals["PositionRef"])
            self._track(k, t)

    def _on_position(self, d: proto.Decoded, t: int) -> None:
        k = self._full_sample(int(d.signals["SampleLow"]))
        if k is None:
            return
        self._pos[k] = float(d.signals["Position"])
        self._track(k, t)
        src = proto.SOURCE_NAME.get(int(d.signals["AppliedSource"]), "none")
        self.publish("/ddhcd/applied", {
            "sample": (k - 1) & 0xFFFF,
            "mode_piston": proto.WIRE_MODE[int(d.signals["AppliedPiston"])],  # +1/0/-1
            "mode_rod": proto.WIRE_MODE[int(d.signals["AppliedRod"])],
            "source": src, "age": int(d.signals["AppliedAge"])}, t)

    def _on_failed(self, d: proto.Decoded, t: int) -> None:
        """CTRL_INFO group 7: the chambers the health monitor declared failed, named
        (``failed``: "piston 3, rod 12" or "none", a state for the transitions panel)."""
        banks = {}
        for bank, sig in (("piston", "FailedPiston"), ("rod", "FailedRod")):
            mask = int(d.signals[sig])
            banks[bank] = [i for i in range(mask.bit_length()) if mask >> i & 1]
        names = [f"{b} {i}" for b, idx in banks.items() for i in idx]
        self.publish("/ddhcd/chambers", {
            "failed": ", ".join(names) or "none", "count": len(names),
            "failed_piston": banks["piston"], "failed_rod": banks["rod"]}, t)

    def _full_sample(self, low: int) -> int | None:
        """The 16-bit sample of a frame that carries its low 8 bits: the newest SHAFT's
        (the sample's first frame), when they agree."""
        k = self._sample_of_shaft
        if k is None or (k & 0xFF) != low:
            return None
        return k

    def _track(self, k: int, t: int) -> None:
        if k in self._pos and k in self._refs:
            p, r = self._pos.pop(k), self._refs.pop(k)
            self.publish("/ddhcd/tracking", {"sample": k, "position_mm": p,
                                             "reference_mm": r, "error_mm": p - r}, t)
        for old in [s for s in self._pos if (k - s) & 0xFFFF > 50]:
            del self._pos[old]
        for old in [s for s in self._refs if (k - s) & 0xFFFF > 50]:
            del self._refs[old]


def _ns(msg: can.Message) -> int:
    return int((msg.timestamp or 0.0) * 1e9)


class LiveServer:
    """The Foxglove side: a channel per topic on the SDK's WebSocket server (and, with
    ``mcap``, an MCAP file written by the same SDK)."""

    def __init__(self, port: int, host: str = "127.0.0.1", mcap: str | None = None,
                 codec: proto.Codec | None = None, allowed_origins: tuple[str, ...] = ()
                 ) -> None:
        import socket

        import foxglove  # the `live` extra

        from ddhcd_rt.ops.origin_gate import OriginGate

        try:   # an address that does not resolve: said before anything starts
            socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError) as exc:
            raise UsageError(f"cannot serve on {host}:{port}: {exc}") from None

        self._fg = foxglove
        self.channels: dict[str, Any] = {}
        self.schemas: dict[str, dict[str, Any]] = {
            **{f"/ddhcd/{n}": s for n, s in frame_schemas(codec or proto.Codec()).items()},
            "/ddhcd/tracking": TRACKING_SCHEMA, "/ddhcd/applied": APPLIED_SCHEMA,
            "/ddhcd/rejected": REJECTED_SCHEMA, "/ddhcd/chambers": CHAMBERS_SCHEMA}
        self.writer = foxglove.open_mcap(mcap, allow_overwrite=True) if mcap else None
        for topic, schema in self.schemas.items():  # advertised from the start
            self.channels[topic] = foxglove.Channel(topic, schema=schema)
        # the SDK's server on an ephemeral loopback port, behind the Origin check on the
        # user's address (the SDK has none: a page in the operator's browser could read
        # every channel)
        self.server = foxglove.start_server(name="ddhcd", host="127.0.0.1", port=0)
        try:
            self.gate = OriginGate(host, port, self.server.port, allowed_origins)
        except OSError as exc:   # an address it cannot bind or find
            self.server.stop()
            if self.writer is not None:
                self.writer.close()
            raise UsageError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
        self.port = self.gate.port

    def publish(self, topic: str, msg: dict[str, Any], t_ns: int) -> None:
        self.channels[topic].log(msg, log_time=t_ns)

    def close(self) -> None:
        self.gate.close()
        self.server.stop()
        if self.writer is not None:
            self.writer.close()


# the panels of the shipped layout (deploy/foxglove-layout.json): (title, [(path, label)])
PLOTS = (
    ("Position (mm)", [("/ddhcd/tracking.position_mm", "position"),
                       ("/ddhcd/tracking.reference_mm", "reference")]),
    ("Tracking error (mm)", [("/ddhcd/tracking.error_mm", "position - reference")]),
    ("Pressures (bar)", [("/ddhcd/PRESSURE.PressurePiston", "piston side"),
                         ("/ddhcd/PRESSURE.PressureRod", "rod side"),
                         ("/ddhcd/ACCUMULATOR.AccPressurePiston", "accumulator, piston"),
                         ("/ddhcd/ACCUMULATOR.AccPressureRod", "accumulator, rod")]),
    ("Displacement fractions u", [("/ddhcd/CTRL_LOG.FractionPiston", "piston bank"),
                                  ("/ddhcd/CTRL_LOG.FractionRod", "rod bank")]),
    ("Velocity estimate (mm/s)", [("/ddhcd/CTRL_LOG.VelocityEst", "v estimate")]),
)
STATES = (("/ddhcd/CTRL_STATUS.State_name", "controller"),
          ("/ddhcd/CTRL_STATUS.Reason_name", "controller reason"),
          ("/ddhcd/RIG_STATUS.State_name", "rig"),
          ("/ddhcd/applied.source", "command source"),
          ("/ddhcd/chambers.failed", "chambers declared failed"))


def layout_json() -> str:
    """The Foxglove layout for ``ddhcd live``, built with the SDK's layout types: the
    position against its reference, the tracking error, the pressures, the displacement
    fractions and the velocity estimate as plots; the states, reasons and the command
    source as state transitions; the controller's heartbeat as raw messages."""
    from foxglove import layouts as L  # the `live` extra

    def plot(title: str, series: list[tuple[str, str]]) -> Any:
        return L.PlotPanel(title=title, config=L.PlotConfig(
            paths=[L.PlotSeries(value=p, label=lab, timestamp_method="receiveTime")
                   for p, lab in series], show_legend=True, is_synced=True))

    plots = [L.SplitItem(content=plot(t, s)) for t, s in PLOTS]
    states = L.StateTransitionsPanel(title="States and command source",
                                     config=L.StateTransitionsConfig(
                                         paths=[L.StateTransitionsSeries(value=p, label=lab)
                                                for p, lab in STATES], is_synced=True))
    raw = L.RawMessagesPanel(config=L.RawMessagesConfig(topic_path="/ddhcd/CTRL_STATUS"))
    side = L.SplitContainer(direction="column", items=[
        L.SplitItem(proportion=2, content=states), L.SplitItem(content=raw)])
    content = L.SplitContainer(direction="row", items=[
        L.SplitItem(proportion=2, content=L.SplitContainer(direction="column", items=plots)),
        L.SplitItem(content=side)])
    return L.Layout(content=content).to_json()
