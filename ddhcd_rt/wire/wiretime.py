"""The time a real CAN bus takes: one wire that carries one frame at a time, each for its
worst-case number of bits at the bit rate. Each node sends its own frames in the order it
queued them (a SocketCAN interface's transmit queue is a FIFO); when the wire falls idle,
of the nodes' first waiting frames the one with the lowest id goes next (arbitration: a
dominant bit wins, so the lower id). udp_multicast
and vcan deliver a frame in microseconds, any number at once; a rig on a 500 kbit/s bus
sees SHAFT, PRESSURE and POSITION of a sample only 0.81 ms after the sample instant, and
the command 0.27 ms after it was sent, plus whatever lower-priority frame was on the wire.

``CanWire`` is that wire as a model: frames are ``submit``-ted when their sender queues
them (any node), ``due()`` says when the next one is off the wire, ``done(now)`` hands out
those that are, in order. The plant emulator runs its frames and the controller's through
it (``plant-emulator run --bitrate N``, ``ddhcd loopback --bitrate N``): the rig's frames
go onto the udp/vcan bus when the model has them off the wire, the controller's reach the
rig's latch then. Times in s (``time.monotonic``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import can

from ddhcd_rt.core.stats import percentiles
from ddhcd_rt.wire.protocol import frame_bits_worst_case


def frame_time_s(msg: can.Message, bitrate: float) -> float:
    """Worst-case time of ``msg`` on a classic CAN bus at ``bitrate`` bit/s, interframe
    space included (``protocol.frame_bits_worst_case``): 270 us for 8 bytes at 500 k."""
    return frame_bits_worst_case(msg.dlc, msg.is_extended_id) / bitrate


@dataclass
class _Queued:
    msg: can.Message
    origin: str
    t_ready: float
    seq: int

    @property
    def prio(self) -> tuple[int, float, int]:
        return (self.msg.arbitration_id, self.t_ready, self.seq)  # arbitration, then FIFO


class CanWire:
    """One classic CAN bus at ``bitrate`` bit/s, its nodes named by ``origin``. Not
    thread-safe: one loop drives it.

    Nothing is decided ahead: which frame is on the wire is worked out when ``done`` is
    asked, from all frames submitted by then, so a frame learnt of late (received a while
    ago, taken only now) still wins the arbitration it would have won."""

    def __init__(self, bitrate: float) -> None:
        if bitrate <= 0:
            raise ValueError("bitrate must be positive")
        self.bitrate = float(bitrate)
        self._queue: list[_Queued] = []
        self._seq = 0
        self.busy_until = float("-inf")        # the last frame came off the wire then
        self.busy_s = 0.0                      # time the wire carried frames
        self.t_first: float | None = None
        self.frames: Counter[str] = Counter()  # by origin
        self.queue_delay_s: dict[int, list[float]] = {}  # by id: waiting for the wire

    def submit(self, msg: can.Message, t_ready: float, origin: str) -> None:
        """``msg`` is queued for transmission by ``origin`` at ``t_ready``."""
        self._seq += 1
        self._queue.append(_Queued(msg, origin, t_ready, self._seq))
        if self.t_first is None or t_ready < self.t_first:
            self.t_first = t_ready

    def _next(self) -> tuple[_Queued, float, float] | None:
        """The frame the wire carries next: (frame, start, end)."""
        if not self._queue:
            return None
        heads: dict[str, _Queued] = {}
        for q in self._queue:  # in submission order: each node's first waiting frame
            heads.setdefault(q.origin, q)
        idle = self.busy_until
        ready = [q for q in heads.values() if q.t_ready <= idle]
        q = (min(ready, key=lambda q: q.prio) if ready
             else min(heads.values(), key=lambda q: (q.t_ready, q.prio)))
        start = max(idle, q.t_ready)
        return q, start, start + frame_time_s(q.msg, self.bitrate)

    def due(self) -> float | None:
        """When the next frame comes off the wire as far as known now (None: none)."""
        n = self._next()
        return None if n is None else n[2]

    def done(self, now: float) -> list[tuple[can.Message, str, float]]:
        """The frames off the wire by ``now``: (frame, origin, time it was off), in order."""
        out = []
        while (n := self._next()) is not None and n[2] <= now:
            q, start, end = n
            self._queue.remove(q)
            self.busy_until = end
            self.busy_s += end - start
            self.frames[q.origin] += 1
            d = self.queue_delay_s.setdefault(q.msg.arbitration_id, [])
            d.append(start - q.t_ready)
            if len(d) > 100_000:
                del d[:50_000]
            out.append((q.msg, q.origin, end))
        return out

    def report(self, now: float) -> dict[str, Any]:
        span = (now - self.t_first) if self.t_first is not None else 0.0
        delays = {f"0x{fid:03x}": percentiles(v, 1e6)
                  for fid, v in sorted(self.queue_delay_s.items())}
        return {"bitrate": self.bitrate, "frames": dict(self.frames),
                "load": self.busy_s / span if span > 0 else 0.0,
                "queue_delay_us": delays}



