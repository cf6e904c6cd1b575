"""The fault runner's row from the nodes' summaries: what counts as a node's reaction to
the fault. A rig stall (samples it idled while it was itself over a period late) in the
window is the machine's, not a detection: a CI run of the corrupt fault took one as the
row's state ("idle (the rig itself late)") before the controller's HOLD (e2e_error)."""

from __future__ import annotations

import math

import pytest

from ddhcd_rt.ops.faults.kinds import REGISTRY, Fault
from ddhcd_rt.ops.faults.runner import idle_causes, row
from ddhcd_rt.runtime.summary import ControllerSummary

TS, MARGIN, H, HOLD = 0.002, 0.3e-3, 6, 3e-3
T0 = 100.0


def _summaries(events, hold_at=0.0045):
    t0 = 10.0
    gw = {"start_sample": 500, "t_start": t0, "t_end": t0 + 0.5, "injected": {},
          "first_hit": {"to_ctl": (t0 + 0.003, 503), "to_rig": (t0 + 0.001, 501)},
          "drift_mm": None, "creep_mm": None, "error": None}
    cs = ControllerSummary(
        gains_id="ab", state="RUN", last_sample=1000,
        transitions=[(-1, "READY", "waiting_for_stream"), (2, "RUN", "none"),
                     (504, "HOLD", "e2e_error"), (510, "RUN", "none")],
        transition_t=[0.0, 0.1, t0 + hold_at, t0 + 0.02],
        rejected_frames={"bad_crc": 3}, max_position_error_m=1e-4, holds=1,
        compute_us={}, samples_run=1000, resyncs=0)
    rs = {"command_events": [(k, kind, t0 + dt) for k, kind, dt in events],
          "rejected_frames": {}, "missing_commands": 0,
          "applied": {"fresh": 990, "idled": 0, "planned": 0}, "late_commands": 0,
          "bad_commands": 0, "samples": 1000}
    return gw, rs, cs


def _row(events, **kw):
    gw, rs, cs = _summaries(events, **kw)
    return row(REGISTRY["corrupt"](Fault("corrupt")), gw, rs, cs, ts=TS, margin_s=MARGIN,
               horizon=H, rig_exit=0,
               controller_exit=0, stderr={"rig": "", "controller": ""}, wall_s=1.0,
               buses=("a", "b"))


def test_a_rig_stall_in_the_window_is_not_the_faults_detection():
    r = _row([(501, "idled_late", 0.002), (502, "idled_late", 0.0025)])
    assert r["detected_by"] == "controller" and r["state"] == "HOLD (e2e_error)"
    assert r["rig_detection_ms"] is None
    assert r["idled_late_in_window"] == 2          # still counted, apart


def test_the_rigs_own_reaction_still_counts():
    r = _row([(501, "idled_late", 0.002), (502, "bad", 0.0022)])
    assert r["detected_by"] == "rig" and r["state"] == "idle (bad command)"
    assert r["rig_detection_ms"] == 1.2
    assert r["rig_detection_stream_samples"] == 1   # the latch after the one first hit


def test_a_node_stalled_by_the_machine_still_noticed_at_the_first_frame_it_took():
    """A CI run of the corrupt fault: the controller held 4.25 ms after the first bad
    frame (2.12 periods, the machine had it away), at the sample of that frame: in the
    sample stream it noticed at once; the wall time is the platform's share."""
    r = _row([], hold_at=0.003 + 0.00425)
    assert r["controller_detection_samples"] == 2.12
    assert r["controller_detection_stream_samples"] == 1   # HOLD at 504, first hit 503
    # one that let five samples of the fault go by is late in the stream too
    gw, rs, cs = _summaries([], hold_at=0.0045)
    cs.transitions[2] = (508, "HOLD", "e2e_error")
    slow = row(REGISTRY["corrupt"](Fault("corrupt")), gw, rs, cs, ts=TS, margin_s=MARGIN,
               horizon=H, rig_exit=0, controller_exit=0,
               stderr={"rig": "", "controller": ""}, wall_s=1.0, buses=("a", "b"))
    assert slow["controller_detection_stream_samples"] == 5


# -- why a sample was idled: the way of the command that had the most time ----------------
def _passages(n=600, plan=H, ctl_s=0.4e-3, edit=None, hold=HOLD):
    """The gateway's record of a run with every frame held 3 ms each way: the rig's SHAFT
    of sample j at the gateway 0.1 ms after its instant, on after the hold (+0.05 ms), the
    controller's answer (the command of j + 1) ``ctl_s`` later, on after the hold.
    ``edit(j, shaft, cmd)`` changes one sample's record."""
    to_ctl, to_rig = {}, {}
    for j in range(n):
        sh_in = T0 + j * TS + 0.1e-3
        sh = [sh_in, sh_in + hold + 0.05e-3, math.nan]
        cm = [sh[1] + ctl_s, sh[1] + ctl_s + hold + 0.05e-3, float(plan)]
        if edit is not None:
            edit(j, sh, cm)
        to_ctl[j], to_rig[j + 1] = sh, cm
    return {"to_ctl": to_ctl, "to_rig": to_rig}


def _why(passages, idled=(520,), share=None):
    if share is None:  # the delay fault's: its hold on each gateway hop
        share = REGISTRY["delay"](Fault("delay", delay_s=HOLD)).link_share_s
    return idle_causes(list(idled), passages, t0=T0, ts=TS, margin_s=MARGIN, horizon=H,
                       share_s=share)


def _only(r, cause, n=1):
    assert r["causes"][cause] == n, r
    assert sum(r["causes"].values()) == n, r


def test_an_idle_with_a_covering_plan_at_the_rig_in_time_is_the_latch_rules_fault():
    # every command 3 samples old at the rig: 517's plan was there for 520
    _only(_why(_passages()), "ignored")


def _stall(link, ms, first=508, last=521):
    def edit(j, sh, cm):
        if first <= j <= last:
            if link == "rig":
                sh[0] += ms * 1e-3
                sh[1] += ms * 1e-3
                cm[0] += ms * 1e-3
                cm[1] += ms * 1e-3
            elif link == "controller":
                cm[0] += ms * 1e-3
                cm[1] += ms * 1e-3
            elif link == "gateway_to_rig":
                cm[1] += ms * 1e-3
            elif link == "gateway_to_controller":
                sh[1] += ms * 1e-3
                cm[0] += ms * 1e-3
                cm[1] += ms * 1e-3
    return edit


def test_a_stall_beyond_the_plans_reach_is_put_on_the_link_that_stalled():
    for link in ("rig", "gateway_to_controller", "controller", "gateway_to_rig"):
        r = _why(_passages(edit=_stall(link, 6.0)))
        _only(r, link)
        assert r["worst_link_ms"][link] >= 6.0
    # a controller 6 ms late: 6.4 ms against its 1.7 ms, the others on time
    r = _why(_passages(edit=_stall("controller", 6.0)))
    assert r["worst_link_ms"]["controller"] == 6.4


def test_a_stall_the_plans_bridge_is_no_excuse():
    # 4 ms more in the controller: 515's command still reaches the rig before 520's cut
    _only(_why(_passages(edit=_stall("controller", 4.0))), "ignored")


def test_a_command_never_sent_is_the_controllers_and_one_dropped_on_the_way_the_faults():
    def silent(j, sh, cm):
        if 508 <= j <= 521:
            cm[:] = [math.nan] * 3
    _only(_why(_passages(edit=silent)), "controller")

    def dropped(j, sh, cm):
        if 508 <= j <= 521:
            cm[1] = math.nan
    _only(_why(_passages(edit=dropped)), "fault")


def test_plans_too_short_for_the_hold_are_found_with_every_link_on_time():
    # three modes a command: at 3 ms each way, 517's plan ends at 519 and 518 comes late
    _only(_why(_passages(plan=3)), "within_allowance")


def _stop(window_s):
    return REGISTRY["stall-controller"](Fault("stall-controller", window_s=window_s))


def test_the_stop_of_a_stalled_controller_is_the_faults_share_not_the_platforms():
    """stall-controller: the gateway holds nothing; the controller's answer is late by
    the stop itself, which is the fault's, plus whatever the machine adds, which is the
    platform's (a flaky test counted both as the platform's)."""
    assert _stop(0.006).link_share_s == {"controller": 0.006}
    # stopped 12 ms, beyond the plans' reach, and otherwise on time: the plans are short
    stopped = _passages(hold=0.0, edit=_stall("controller", 12.0))
    _only(_why(stopped, share=_stop(0.012).link_share_s), "within_allowance")
    # a 6 ms stop the plans bridge, but the controller took 12.4 ms: 6.4 its own
    r = _why(stopped, share=_stop(0.006).link_share_s)
    _only(r, "controller")
    assert r["worst_link_ms"]["controller"] == 6.4
    # the same 12 ms with no stop at all: all of it the controller's
    assert _why(stopped, share={})["worst_link_ms"]["controller"] == 12.4
    with pytest.raises(ValueError, match="not wire"):
        _why(stopped, share={"wire": 1e-3})


def _stopped(at, ms):
    """The controller stopped ``ms`` from ``at`` (s after T0): the SHAFTs that came in
    meanwhile are never answered (it catches up on them), the first after it is."""
    a, b = T0 + at, T0 + at + ms * 1e-3

    def edit(j, sh, cm):
        if a <= sh[1] <= b:
            cm[:] = [math.nan] * 3
    return edit


def test_a_command_a_stopped_controller_never_sent_is_the_stops_while_it_lasts():
    # stopped 12 ms from just after sample 513's SHAFT: 515..520 are never answered, the
    # plans reach 10 ms: 520 idles, and the stop was the fault's (the plans are short)
    stopped = _passages(hold=0.0, edit=_stopped(513 * TS + 0.2e-3, 12.0))
    _only(_why(stopped, share=_stop(0.012).link_share_s), "within_allowance")
    # a 6 ms stop: the controller's 6 ms more are the platform's
    _only(_why(stopped, share=_stop(0.006).link_share_s), "controller")


def test_the_gain_log_count_sees_every_module_of_the_gain_service():
    """The row's ``gain_log_lines`` (the gain flood test bounds it) counts the lines of
    every module the gain service logs from; it once counted only the wiring's after
    the service and the transport moved to modules of their own."""
    import logging

    from ddhcd_rt.ops.faults.runner import GAIN_LOG
    from ddhcd_rt.runtime import gain_server, gain_service, gain_store, gain_transport

    for mod in (gain_server, gain_service, gain_store, gain_transport):
        name = mod.log.name
        assert isinstance(mod.log, logging.Logger)
        assert GAIN_LOG.search(f"{name}: a line"), name
    assert not GAIN_LOG.search("ddhcd_rt.runtime.node: a line")


@pytest.mark.parametrize("shafts_since_end, after, done", [
    (100, None, False),     # the window just closed, the controller not yet in RUN
    (100, 300, True),       # back in RUN for RECOVERY_S of samples: a normal end
    (100, 200, False),      # back, not for long enough yet
    (30_000, 200, True),    # back now and then only, GIVE_UP_S since the window: ends
    (30_000, None, True),   # never back: ends as well
])
def test_a_run_after_its_window_ends_on_recovery_or_after_give_up(shafts_since_end, after,
                                                                  done):
    """The run's end rule (the rig is then stopped): a controller held again and again on
    a starved machine, in RUN only now and then, must not keep the run going to the rig's
    own limit (once 40 s, till a counter outgrew its field)."""
    from types import SimpleNamespace

    from ddhcd_rt.ops.faults.runner import GIVE_UP_S, RECOVERY_S, _enough

    assert RECOVERY_S / TS == 250 and GIVE_UP_S / TS == 30_000
    gw = SimpleNamespace(t_start=1.0, ended=True, shafts_at_end=1000,
                         shafts=1000 + shafts_since_end, samples_after_recovery=after)
    assert _enough(gw, 2.0, TS) is done
    gw.ended = False       # the window still open: never
    assert _enough(gw, 2.0, TS) is False
