"""The CAN wire model (``--bitrate``): one frame at a time, each for its worst-case bit
time, each node's frames in its queue's order, of the nodes' first frames the lowest id
when the wire falls idle, no frame preempted."""

from __future__ import annotations

import can
import pytest

from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.wiretime import CanWire, frame_time_s

US = 1e-6


def _m(fid: int, dlc: int = 8) -> can.Message:
    return can.Message(arbitration_id=fid, data=bytes(dlc), is_extended_id=False)


def test_an_8_byte_frame_takes_its_worst_case_bits():
    assert frame_time_s(_m(P.SHAFT), 500_000) == pytest.approx(270 * US)
    assert frame_time_s(_m(P.SHAFT), 1_000_000) == pytest.approx(135 * US)
    assert frame_time_s(_m(P.SHAFT, 0), 500_000) == pytest.approx(110 * US)


def test_a_sample_s_frames_go_one_after_the_other():
    w = CanWire(500_000)
    for fid in (P.SHAFT, P.PRESSURE, P.POSITION):
        w.submit(_m(fid), 0.0, "rig")
    assert w.due() == pytest.approx(270 * US)
    assert w.done(269 * US) == []
    out = w.done(1.0)
    assert [m.arbitration_id for m, _, _ in out] == [P.SHAFT, P.PRESSURE, P.POSITION]
    assert [t for *_, t in out] == pytest.approx([270 * US, 540 * US, 810 * US])


def test_the_lowest_id_wins_when_the_wire_falls_idle_and_nothing_is_preempted():
    w = CanWire(1_000_000)
    w.submit(_m(P.RIG_INFO), 0.0, "rig")        # on the wire from 0
    w.submit(_m(P.POSITION), 10 * US, "rig")
    w.submit(_m(P.VALVE_CMD), 20 * US, "ctl")   # the highest priority, queued later
    out = w.done(1.0)
    assert [m.arbitration_id for m, _, _ in out] == [P.RIG_INFO, P.VALVE_CMD, P.POSITION]
    assert out[1][2] == pytest.approx(270 * US)  # waited for INFO, not preempting it
    assert w.queue_delay_s[P.VALVE_CMD] == pytest.approx([115 * US])


def test_a_frame_learnt_of_late_still_wins_its_arbitration():
    """The emulator takes the controller's frames when its loop gets to them; one received
    before the wire fell idle is submitted with that time and still goes first."""
    w = CanWire(500_000)
    w.submit(_m(P.SHAFT), 0.0, "rig")
    w.submit(_m(P.ACCUMULATOR), 0.0, "rig")
    assert [m.arbitration_id for m, _, _ in w.done(100 * US)] == []
    w.submit(_m(P.VALVE_CMD), 50 * US, "ctl")    # received at 50 us, taken at 100 us
    out = w.done(1.0)
    assert [m.arbitration_id for m, _, _ in out] == [P.SHAFT, P.VALVE_CMD, P.ACCUMULATOR]
    assert [o for _, o, _ in out] == ["rig", "ctl", "rig"]


def test_an_idle_wire_carries_a_frame_from_when_it_is_queued():
    w = CanWire(500_000)
    w.submit(_m(P.SHAFT), 0.0, "rig")
    assert len(w.done(1e-3)) == 1
    w.submit(_m(P.VALVE_CMD), 5e-3, "ctl")
    assert w.due() == pytest.approx(5e-3 + 270 * US)
    assert len(w.done(5e-3 + 270 * US)) == 1
    rep = w.report(5e-3 + 270 * US)
    assert rep["frames"] == {"rig": 1, "ctl": 1}
    assert rep["load"] == pytest.approx(540 * US / (5e-3 + 270 * US))
    with pytest.raises(ValueError):
        CanWire(0)


def test_a_node_sends_in_its_queue_s_order_and_arbitrates_only_its_first_frame():
    """A rig that queued two samples at once (it was late) sends them in order, sample by
    sample, not all SHAFTs first; the controller's command still wins against the rig's
    first waiting frame."""
    w = CanWire(500_000)
    for _ in range(2):
        for fid in (P.SHAFT, P.PRESSURE, P.POSITION):
            w.submit(_m(fid), 0.0, "rig")
    w.submit(_m(P.VALVE_CMD), 100 * US, "ctl")
    out = w.done(1.0)
    assert [m.arbitration_id for m, _, _ in out] == [
        P.SHAFT, P.VALVE_CMD, P.PRESSURE, P.POSITION, P.SHAFT, P.PRESSURE, P.POSITION]
    assert [o for _, o, _ in out].count("ctl") == 1
