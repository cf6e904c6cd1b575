"""``ddhcd live``: watch a running loop in the Foxglove app (and record it to MCAP)."""

from __future__ import annotations

import argparse
import logging
import signal
import time

from ddhcd_rt.config.args import add_ready_fd, bus_spec, out_file, port, positive_float
from ddhcd_rt.core.errors import UsageError

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.core.rt import announce_ready
    from ddhcd_rt.ops.live import LiveDecoder, LiveServer, layout_json
    from ddhcd_rt.wire import protocol as proto
    from ddhcd_rt.wire.bus import MalformedFrame, open_bus

    if args.write_layout:
        with open(args.write_layout, "w") as fh:
            fh.write(layout_json() + "\n")
        return 0
    if args.bus is None:
        raise UsageError("--bus is required (or --write-layout FILE)")

    codec = proto.Codec()  # one compiled codec for the schemas and the decoder
    server = LiveServer(args.port, args.host, args.mcap, codec=codec,
                        allowed_origins=tuple(args.allow_origin))
    dec = LiveDecoder(server.publish, codec)
    stop = False

    def _stop(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    t_end = time.monotonic() + args.duration if args.duration else None
    try:
        with open_bus(args.bus) as bus:
            log.info("serving %s on ws://%s:%d (Foxglove: open connection, Foxglove "
                     "WebSocket)%s", args.bus, args.host, server.port,
                     f", recording {args.mcap}" if args.mcap else "")
            announce_ready(args.ready_fd)
            while not stop and (t_end is None or time.monotonic() < t_end):
                try:
                    msg = bus.recv(timeout=0.1)
                except MalformedFrame:
                    dec.rejected["malformed"] += 1
                    continue
                if msg is not None:
                    dec.feed(msg)
    finally:
        server.close()
    log.info("frames %s, rejected %s", dict(dec.frames), dict(dec.rejected))
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("live", help="serve the bus's signals to the Foxglove app "
                                    "(WebSocket), optionally to MCAP")
    p.add_argument("--bus", metavar="INTERFACE:CHANNEL", type=bus_spec,
                   help="the bus to watch (required unless --write-layout)")
    p.add_argument("--port", type=port, default=8765, help="WebSocket port (default 8765; "
                                                          "0: a free one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; 0.0.0.0 for other hosts)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="a web origin whose pages may connect (repeatable; e.g. "
                        "https://app.foxglove.dev for Foxglove's web app). Default: none: "
                        "only clients that send no Origin (the desktop app, scripts); a "
                        "page of any other site in the operator's browser is refused")
    p.add_argument("--mcap", metavar="FILE.mcap", type=out_file,
                   help="also record every topic to this MCAP file")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--write-layout", metavar="FILE.json", type=out_file,
                   help="write the Foxglove layout for these topics (as shipped in "
                        "deploy/foxglove-layout.json) and exit")
    add_ready_fd(p)
    p.set_defaults(func=run)
