"""The controller's pure parts, with plain calls: the supervisor's states and books
(``runtime.supervisor``), the gain-swap hand-off (``runtime.swap``) and the typed summary
(``runtime.summary``). No bus, no clock, no thread (a swap handed across threads is in
tests/integration/test_commands.py)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from ddhcd_rt.runtime.summary import ControllerSummary
from ddhcd_rt.runtime.supervisor import IDLED_WINDOW, Action, Supervisor
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire.protocol import Reason, State


def running(resume: int = 3, idled_hold: int = 5) -> tuple[Supervisor, list]:
    seen: list = []
    sup = Supervisor(resume, idled_hold, seen.append)
    sup.ready()
    for k in range(resume):
        sup.sample(k, consecutive=True, behind=False)
    assert sup.state == State.RUN
    return sup, seen


def test_resume_takes_the_configured_consistent_samples_in_a_row():
    sup = Supervisor(resume_samples=3, idled_hold=5)
    sup.ready()
    assert (sup.state, sup.reason) == (State.READY, Reason.waiting_for_stream)
    assert [sup.sample(k, True, False) for k in range(2)] == [Action.IDLE, Action.IDLE]
    sup.hold(Reason.e2e_error, 1)  # a reason to hold in READY keeps READY, counts again
    assert (sup.state, sup.reason, sup.holds) == (State.READY, Reason.e2e_error, 0)
    assert [sup.sample(k, True, False) for k in range(2, 5)] == [
        Action.IDLE, Action.IDLE, Action.RESUME]
    assert sup.state == State.RUN and sup.first_run_sample == 4 and sup.run_from == 5
    assert sup.sample(5, True, False) is Action.DECIDE


def test_a_hold_counts_once_and_the_run_resumes_bumplessly_from_it():
    sup, seen = running()
    sup.hold(Reason.sample_timeout, 10)
    sup.hold(Reason.sample_timeout, 11)   # the same hold: no new transition, no new count
    assert (sup.holds, sup.sample_timeouts, len(seen)) == (1, 1, 3)
    assert seen[-1].previous == State.RUN and seen[-1].state == State.HOLD
    assert [sup.sample(k, True, False) for k in (12, 13, 14)] == [
        Action.IDLE, Action.IDLE, Action.RESUME]
    assert sup.run_from == 15 and sup.first_run_sample == 2   # the first RUN stays


def test_out_of_order_holds_and_a_sample_behind_is_caught_up_on_only_in_run():
    sup, _ = running()
    assert sup.sample(3, True, behind=True) is Action.CATCH_UP
    assert sup.sample(9, consecutive=False, behind=False) is Action.IDLE
    assert (sup.state, sup.reason) == (State.HOLD, Reason.out_of_order)
    assert sup.good_run == 1   # the out-of-order sample is the first towards a resume
    assert sup.sample(10, True, behind=True) is Action.NONE   # too old to resume on


def test_idled_samples_of_the_run_are_misses_and_enough_of_them_hold():
    sup, _ = running(resume=3, idled_hold=3)
    assert sup.rig_applied(2, "idled", True)   # the law follows what the rig applied;
    assert sup.deadline_misses == 0              # before this run's first command: no miss
    assert sup.rig_applied(3, "fresh", True) and not sup.rig_applied(4, "fresh", False)
    for k in (10, 10 + IDLED_WINDOW, 10 + 2 * IDLED_WINDOW):   # far apart: no hold
        sup.rig_applied(k, "idled", True)
    assert sup.deadline_misses == 3 and sup.state == State.RUN
    for k in (200, 201):
        sup.rig_applied(k, "idled", True)
    assert sup.state == State.RUN
    sup.rig_applied(202, "idled", True)   # 3 of the last 50
    assert (sup.state, sup.reason) == (State.HOLD, Reason.rig_idled)
    assert sup.transitions[-1].sample == 203   # the report of 202 came with sample 203
    assert sup.rig_applied(203, "idled", True)   # idled in a hold: not a miss, and the
    #                                                 law follows it (it tracks the hold)
    assert sup.deadline_misses == 6 and sup.miss_samples == [10, 60, 110, 200, 201, 202]
    assert not sup.rig_applied(204, "none", True)


def test_shutdown_keeps_the_state_and_names_the_reason():
    sup, seen = running()
    sup.shutdown(40)
    assert (sup.state, sup.reason) == (State.RUN, Reason.shutdown)
    assert (seen[-1].sample, seen[-1].previous) == (40, State.RUN)


def _gains(gid: str) -> SimpleNamespace:
    return SimpleNamespace(id=gid)




def test_a_swap_the_loop_never_takes_is_withdrawn():
    swaps = GainSwaps()
    assert swaps.request(_gains("c3"), "upload", timeout_s=0.0) == -1
    assert not swaps.pending and swaps.take() is None


def test_the_summary_reads_back_what_it_wrote_and_refuses_other_files():
    s = ControllerSummary(gains_id="ab", state="RUN", samples_run=10, last_sample=12,
                          transitions=[(-1, "READY", "waiting_for_stream"), (2, "RUN", "none")])
    d = s.to_dict()
    assert ControllerSummary.from_dict(d) == s
    with pytest.raises(ValueError, match="unknown keys samples"):
        ControllerSummary.from_dict({**d, "samples": 3})
    with pytest.raises(ValueError, match="gains_id"):
        ControllerSummary.from_dict({k: v for k, v in d.items() if k != "gains_id"})


def test_state_at_stream_end_ignores_the_hold_after_the_last_sample():
    trans = [[-1, "READY", "waiting_for_stream"], [2, "RUN", "none"], [40, "HOLD", "e2e_error"],
             [43, "RUN", "none"], [99, "HOLD", "sample_timeout"], [99, "HOLD", "shutdown"]]

    def end(rows):
        return ControllerSummary.from_dict({"gains_id": "ab", "state": "HOLD",
                                            "samples_run": 1, "last_sample": 99,
                                            "transitions": rows}).state_at_stream_end()

    assert end(trans) == "RUN"
    # the end-of-stream timeout logged a few samples before the rig's last (a stall near
    # the end of a run)
    trans[4][0] = 95
    assert end(trans) == "RUN"
    # a hold of another kind before the final silence is the state the stream ended in
    trans.insert(4, [95, "HOLD", "incomplete_sample"])
    assert end(trans) == "HOLD"
    # a run that never got back to RUN after a silence in the middle stays HOLD
    assert end([[2, "RUN", "none"], [50, "HOLD", "sample_timeout"],
                [52, "HOLD", "incomplete_sample"], [99, "HOLD", "sample_timeout"],
                [99, "HOLD", "shutdown"]]) == "HOLD"
