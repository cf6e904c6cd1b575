"""A bus the rig cannot trust: the rig carries out a command only for
a sample it can still apply, from the next sample to the reach of the command's plan;
a counter error that lost frames do not explain, or the controller's heartbeat lost,
drops every stored command. Nothing strokes that a controller did not decide for that
sample. (E2E profile 2 gives no authenticity: a frame with a right CRC and counter for
the next sample is carried out; docs/protocol.md, "Trust".)"""

from __future__ import annotations

import time

from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP
from ddhcd_rt.wire import protocol as P
from plant_emulator.rig import RigNode


def _rig(params, fake_bus, realtime=False):
    rig = RigNode(params, fake_bus(), realtime=realtime, duration_s=2.0)
    strokes: list[tuple[int, int, int]] = []   # (sample, bank, mode) of pump or motor
    real = rig.plant.set_decision

    def set_decision(bank, chamber, mode):
        if mode != IDLE:
            strokes.append((rig._k, bank, mode))
        real(bank, chamber, mode)
    rig.plant.set_decision = set_decision
    return rig, strokes


def _latch(rig, k):
    rig._k = k
    rig._latch(k)


def _far_ahead(codec, first, counter0):
    """16 CRC-valid commands, counters counter0+1.. (the 4-bit counter wraps), PlanLength
    8, pumping and motoring, for samples first, first+8, ...: commands far ahead, from
    any node on the bus."""
    return [codec.valve_cmd(first + 8 * i, [PUMP, MOTOR] * 4, [MOTOR, PUMP] * 4,
                            (counter0 + 1 + i) & 0xF) for i in range(16)]


def test_commands_for_samples_far_ahead_are_refused_with_no_controller(params, fake_bus):
    """No controller at all: 16 valid commands for samples 500-627 sent after the first
    SHAFT were applied (16 fresh, 112 planned, 256 strokes, the cylinder 18 mm on). Now
    each is a wrong_sample and nothing strokes."""
    rig, strokes = _rig(params, fake_bus)
    for m in _far_ahead(rig.codec, 500, -1):
        rig._on_frame(m, 1)
    for k in range(1, 700):
        _latch(rig, k)
    assert rig.rx.rejected["wrong_sample"] == 16
    assert strokes == [] and rig.pending == {}
    assert rig.stats.fresh == 0 and not rig.stats.planned


def test_a_controller_that_stops_leaves_nothing_to_apply_after_its_plans_reach(
        params, fake_bus):
    """A controller drives samples 1-100 and stops; 16 frames sent right after its last
    command, counters c+1..c+16, for samples 500 on: refused, and from the last plan's
    reach on every sample idles."""
    rig, strokes = _rig(params, fake_bus)
    c = rig.codec
    last_counter = 0
    for k in range(1, 101):
        last_counter = k & 0xF
        rig._on_frame(c.valve_cmd(k, [PUMP] * 6, [MOTOR] * 6, last_counter), k)
        _latch(rig, k)
    for m in _far_ahead(c, 500, last_counter):
        rig._on_frame(m, 101)
    for k in range(101, 700):
        _latch(rig, k)
    assert rig.rx.rejected["wrong_sample"] == 16
    assert max(k for k, _, _ in strokes) == 105     # the plan of 100 reaches 105
    assert rig.stats.planned == {a: 1 for a in range(1, 6)}


def test_a_late_command_whose_plan_ends_before_the_next_sample_is_stale(params, fake_bus):
    rig, strokes = _rig(params, fake_bus)
    c = rig.codec
    rig._on_frame(c.valve_cmd(40, [PUMP] * 3, [PUMP] * 3, 0), 43)   # covers 40..42 only
    assert rig.rx.rejected["stale"] == 1 and rig.pending == {} and rig.stats.late == 1
    rig._on_frame(c.valve_cmd(41, [PUMP] * 3, [PUMP] * 3, 1), 43)   # covers 43: kept
    assert 41 in rig.pending
    _latch(rig, 43)
    assert rig.applied == (PUMP, PUMP, "planned", 2)


def test_lost_frames_keep_the_plans_an_out_of_sequence_counter_drops_them(params, fake_bus):
    """Two lost commands skip the counter by as much as the sample (E2E refuses the frame;
    the plan stored bridges it, as before). A frame whose counter does not follow the
    samples (an injected or replayed one) drops everything stored: idle."""
    rig, _ = _rig(params, fake_bus)
    c = rig.codec
    rig._on_frame(c.valve_cmd(10, [PUMP] * 6, [PUMP] * 6, 0), 10)
    _latch(rig, 10)
    _latch(rig, 11)
    _latch(rig, 12)
    rig._on_frame(c.valve_cmd(13, [MOTOR] * 6, [MOTOR] * 6, 3), 13)  # 1 and 2 lost
    assert rig.rx.rejected["counter_skip"] == 1 and 10 in rig.pending
    _latch(rig, 13)
    assert rig.applied == (PUMP, PUMP, "planned", 3)
    # the next from the controller (counter 4, sample 14) follows: accepted
    rig._on_frame(c.valve_cmd(14, [MOTOR] * 6, [MOTOR] * 6, 4), 14)
    _latch(rig, 14)
    assert rig.applied == (MOTOR, MOTOR, "fresh", 0)
    # a copy of an old frame (a replay): counter repeat -> what is stored goes
    rig._on_frame(c.valve_cmd(14, [MOTOR] * 6, [MOTOR] * 6, 4), 15)
    assert rig.rx.rejected["counter_repeat"] == 1 and rig.pending == {}
    _latch(rig, 15)
    assert rig.applied == (IDLE, IDLE, "idled", 0)
    assert rig.latch.dropped == {"counter_error": 1}
    # an injected frame that skips the counter by more than the samples: dropped too
    rig._on_frame(c.valve_cmd(16, [PUMP] * 6, [PUMP] * 6, 5), 16)   # resynchronised
    rig._on_frame(c.valve_cmd(17, [PUMP] * 6, [PUMP] * 6, 9), 17)
    assert rig.pending == {} and rig.latch.dropped == {"counter_error": 2}


def test_the_controllers_heartbeat_lost_drops_what_is_stored(params, fake_bus):
    """In real time: the controller's heartbeat arrived, then none for three of its
    cycles: a stored command, whose plan still covers the sample, is not applied."""
    rig, strokes = _rig(params, fake_bus, realtime=True)
    c = rig.codec
    hb = c.encode(P.CTRL_STATUS, {"State": int(P.State.RUN), "Reason": 0, "GainsId": 0,
                                  "Rejected": 0, "DeadlineMisses": 0}, counter=0)
    now_wall, now = time.time(), time.monotonic()
    hb.timestamp = now_wall - 1.0                     # arrived 1 s ago
    rig._on_frame(hb, 20)
    assert abs(rig._hb_t - (now - 1.0)) < 0.05
    rig._on_frame(c.valve_cmd(20, [PUMP] * 6, [PUMP] * 6, 0), 20)
    _latch(rig, 20)
    assert rig.applied == (IDLE, IDLE, "idled", 0) and strokes == []
    assert rig.latch.dropped == {"heartbeat_lost": 1}
    hb2 = c.encode(P.CTRL_STATUS, {"State": int(P.State.RUN), "Reason": 0, "GainsId": 0,
                                   "Rejected": 0, "DeadlineMisses": 0}, counter=1)
    hb2.timestamp = time.time()                       # and now it is back
    rig._on_frame(hb2, 21)
    rig._on_frame(c.valve_cmd(21, [PUMP] * 6, [PUMP] * 6, 1), 21)
    _latch(rig, 21)
    assert rig.applied == (PUMP, PUMP, "fresh", 0)
