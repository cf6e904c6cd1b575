"""The rig's latch rule with plain calls (``plant_emulator.latch.CommandLatch``): what is
kept, what is applied at a sample, what a counter error does. The rig's node around it is
tested in test_untrusted_bus.py and test_plans.py."""

from __future__ import annotations

from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP
from ddhcd_rt.wire import protocol as P
from plant_emulator.latch import CommandLatch

CODEC = P.Codec()


def cmd(k, counter, plan=4, piston=PUMP, rod=MOTOR):
    """The decoded VALVE_CMD for sample k with a plan of ``plan`` entries (the decision
    and plan - 1 after it), piston pumping and rod motoring throughout."""
    return CODEC.decode(CODEC.valve_cmd(k, [piston] * plan, [rod] * plan, counter & 0xF))


def test_a_command_is_kept_only_while_it_can_still_be_applied():
    la = CommandLatch()
    assert la.offer(cmd(12, 0), k_next=10) == ("wrong_sample", 12)
    assert not la.heard and la.pending == {}
    assert la.offer(cmd(5, 1, plan=4), k_next=10) == ("stale", 5)   # reach ends at 8
    assert la.offer(cmd(8, 2, plan=4), k_next=10) == ("late", 8)    # reaches 10, 11
    assert la.offer(cmd(10, 3), k_next=10) == ("fresh", 10)
    assert la.heard and sorted(la.pending) == [8, 10]


def test_fresh_then_the_newest_covering_plan_then_idle():
    la = CommandLatch()
    la.offer(cmd(10, 0, plan=3), 10)
    got = la.choose(10)
    assert (got.source, got.entry) == ("fresh", 0)
    assert la.modes(got) == ([PUMP, MOTOR], 0)
    assert [(la.choose(k).source, la.choose(k).entry) for k in (11, 12, 13)] == [
        ("planned", 1), ("planned", 2), ("idled", 0)]
    la.offer(cmd(11, 1, plan=2, piston=MOTOR, rod=IDLE), 11)
    got = la.choose(12)   # the newest older command (11) decides, not the older one
    assert (got.source, got.entry, la.modes(got)) == ("planned", 1, ([MOTOR, IDLE], 0))
    assert la.choose(13).source == "idled"   # 11's plan ends; 10's is not looked at


def test_old_commands_go_once_no_plan_can_reach_a_sample_to_come():
    la = CommandLatch()
    la.offer(cmd(10, 0), 10)
    la.choose(10 + P.PLAN_MAX)
    assert 10 in la.pending
    la.choose(11 + P.PLAN_MAX)
    assert la.pending == {}


def test_lost_frames_keep_the_plans_any_other_counter_error_drops_them():
    la = CommandLatch()
    la.offer(cmd(10, 5), 10)
    # the commands for 11 and 12 were lost: 13 comes with the counter 3 on
    assert not la.counter_error(cmd(13, 8), 13) and 10 in la.pending
    assert la.dropped == {}
    # a repeat (a replay or a second sender), then a skip that does not match the samples
    assert la.counter_error(cmd(13, 8), 13) and la.pending == {}
    la.offer(cmd(14, 9), 14)
    assert la.counter_error(cmd(15, 12), 15) and la.pending == {}
    assert la.dropped == {"counter_error": 2}
    la.drop("heartbeat_lost")   # nothing stored: nothing counted
    assert la.dropped == {"counter_error": 2}


def test_an_invalid_entry_idles_its_bank_and_is_counted():
    la = CommandLatch()
    d = cmd(10, 0)
    d.signals["ModeRod0"] = 3   # not a mode on the wire
    la.offer(d, 10)
    assert la.modes(la.choose(10)) == ([PUMP, IDLE], 1)
