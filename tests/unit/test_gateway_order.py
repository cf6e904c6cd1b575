"""The fault gateway keeps each way's order: a delay holds frames in a queue, and when
it ends, a frame that comes in while earlier ones are still held goes on behind them (a
frame that overtook them would be a counter error at the receiver, the gateway's
doing, not a delay's)."""

from __future__ import annotations

import time

import can

from ddhcd_rt.core.timing import IDLE
from ddhcd_rt.ops.faults.gateway import Gateway
from ddhcd_rt.ops.faults.kinds import REGISTRY, Fault
from ddhcd_rt.wire import protocol as proto


class _Sent:
    """A bus that only records what was sent (no socket)."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)


def _samples(bus: _Sent, codec: proto.Codec) -> list[int]:
    return [int(codec.decode(m).signals["Sample"]) for m in bus.sent]


def test_a_frame_after_a_delay_ends_waits_behind_the_held_ones():
    codec = proto.Codec()
    gw = Gateway("udp_multicast:a", "udp_multicast:b", REGISTRY["delay"](Fault("delay")))
    rig, ctl = _Sent(), _Sent()
    gw.bus = {"to_rig": rig, "to_ctl": ctl}
    now = time.monotonic()
    gw.t_start, gw.t_end = now, now + 3600.0          # the window is open
    cmds = [codec.valve_cmd(k, [IDLE] * 5, [IDLE] * 5, 0) for k in (10, 11, 12, 13, 14)]
    gw._on(cmds[0], "to_rig")
    gw._on(cmds[1], "to_rig")
    assert rig.sent == []                            # held 3 ms
    gw.ended = True                                  # the window closes ...
    gw._on(cmds[2], "to_rig")                        # ... and the next one comes in now
    assert rig.sent == []                            # not past the two still held
    # their time has come, but the gateway's loop has not sent them yet (a loaded
    # machine's loop is late to tick): the next frame still waits behind them
    gw._delayed = [(now - 1.0, seq, d, m) for _, seq, d, m in gw._delayed]
    gw._held_until["to_rig"] = now - 1.0
    gw._on(cmds[3], "to_rig")
    assert rig.sent == []
    gw._tick(time.monotonic() + 1.0)
    assert _samples(rig, codec) == [10, 11, 12, 13]
    gw._on(cmds[4], "to_rig")
    assert _samples(rig, codec) == [10, 11, 12, 13, 14]  # nothing held: straight on


def test_without_a_delay_frames_go_straight_on():
    codec = proto.Codec()
    gw = Gateway("udp_multicast:a", "udp_multicast:b", REGISTRY["drop"](Fault("drop")))
    rig = _Sent()
    gw.bus = {"to_rig": rig, "to_ctl": _Sent()}
    gw._on(codec.valve_cmd(7, [IDLE] * 5, [IDLE] * 5, 0), "to_rig")
    assert _samples(rig, codec) == [7]
