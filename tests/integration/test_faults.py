"""Fault injection on the real-time loopback (``ddhcd loopback --fault KIND``): the two
nodes as processes on two udp_multicast buses, the gateway between them injecting one
fault from sample 500 for 0.5 s. Each fault must be noticed within 2 samples of the
stream by the node whose input it takes (the reaction's sample less the one the fault
first hit: a node the machine stalled for a while still reacts at the first frame it
takes; the wall time, the platform's share included, is in the row; a silent rig: within
the sample timeout, the reach of the plans), lead to the safe state (controller HOLD: all
idle; rig: its plan while one covers the sample, then every chamber idle), be counted by
class, crash nothing, and the run must recover."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ddhcd_rt.config.params import default_params
from ddhcd_rt.ops.faults import KINDS, Fault, run_fault
from ddhcd_rt.wire import protocol as P

WITHIN = 2  # samples of the stream (the reaction's sample less the one first hit)
HIL = default_params().hil
HIL_TS = default_params().ddm.sample_period_s
#: s of samples a run has at least: the window (from 1 s) and its recovery fit in 2 s, and
#: a run goes on past it until the controller has been back in RUN for
#: ``runner.RECOVERY_S``
DURATION_S = 2.0


@pytest.fixture(scope="module")
def rows():
    return {}


def _run(kind: str) -> dict:
    r = run_fault(Fault(kind), duration_s=DURATION_S)
    print(json.dumps({k: v for k, v in r.items() if k not in ("stderr",)}))
    assert r["crashed"] == [] and r["gateway_error"] is None, r.get("stderr")
    assert r["exits"] == {"rig": 0, "controller": 0}, r.get("stderr")
    assert r["recovered"], r.get("stderr") or r
    for node in ("controller", "rig"):
        assert set(r["rejected"][node]) <= set(P.REJECT_CLASSES)
    # every return to RUN is bumpless: its first command asks for no displacement
    assert r["resume_u_max"] < 1e-9
    return r


def test_kill_plant_holds_on_the_timeout_and_follows_the_restarted_rig():
    r = _run("kill-plant")
    if r["detected_by"] is None:
        # no change to react with: the machine had the controller holding already when
        # the rig died (seen on a slow day beside the vcan guest); it holds on
        assert r["controller_state_at_hit"].startswith("HOLD"), r["timeline_ms"]
        assert r["resyncs"] >= 1
        return
    assert r["detected_by"] == "controller"
    # the controller holds when the plans it sent have run out: the sample timeout
    assert r["controller_detection_samples"] <= HIL.sample_timeout_samples + 1
    assert r["state"] == "HOLD (sample_timeout)"
    assert r["resyncs"] >= 1  # the restarted emulator counts from sample 0 again


@pytest.mark.parametrize("kind", ["kill-controller", "stall-controller"])
def test_a_dead_or_stalled_controller_leaves_every_chamber_idle(kind):
    r = _run(kind)
    # the rig notices the first sample without a fresh command and falls back to the
    # last plan; when it runs out (the horizon), every chamber idles. (A CI run saw the
    # rig itself 8 samples late at the fault's start: 4.66 periods of wall time, and
    # still its first latch after the signal)
    if r["detected_by"] is None:
        # the machine starved the rig over the whole window (on a slow day it ran at a
        # quarter of real time): it idled every sample of it for its own lateness,
        # before a missing command could be its reason; nothing to detect, and the safe
        # state below is what counts
        assert r["idled_in_window"] == 0 and r["idled_late_in_window"] >= 200, r
    else:
        assert r["detected_by"] == "rig" and r["rig_detection_stream_samples"] <= WITHIN
        assert r["rig_reaction"].startswith(("plan (", "idle ("))
    # never a plan beyond the reach of the last command (on a loaded machine the
    # controller may have missed the samples before the signal already: then the rig
    # had no plan left, and idled at once)
    assert 0 <= r["planned_before_idle"] <= HIL.plan_horizon
    # from half a revolution after the start (the strokes already latched) to the end of
    # the window, not one chamber pumped or motored: the load is held by closed valves
    assert r["strokes_while_nobody_drives"] == 0
    # 0.5 s of samples went by without commands (some maybe while the rig itself stalled)
    assert r["idled_in_window"] + r["idled_late_in_window"] >= 200
    if kind == "stall-controller":
        # after SIGCONT the queued samples are older than the plans reach: never decided
        # on, counted as stale; the controller holds, and comes back bumpless (_run)
        assert r["rejected"]["controller"].get("stale", 0) > 100
        assert r["holds"] >= 1


def test_a_stall_shorter_than_the_plans_reach_costs_nothing():
    """SIGSTOP of the controller for 3 samples (6 ms; the plans reach 10 ms): the rig
    applies the plan of the last command for each sample it missed; the controller,
    continued, catches up on the samples it was too late for and does not hold.

    The stop is the fault's; what the machine adds is not: two local runs found the
    controller already late 9 ms before the stop, and the 6 ms on top went past the
    plans. So, as for the delay: a sample idled only where a link overran its allowance
    beyond the stop (never with a covering plan at the rig, never with every link on
    time), and a hold only on such a stall (the machine's, a late or timed-out sample)."""
    window = 3 * default_params().ddm.sample_period_s
    r = run_fault(Fault("stall-controller", window_s=window), duration_s=DURATION_S)
    print(json.dumps({k: v for k, v in r.items() if k not in ("stderr",)}))
    assert r["crashed"] == [] and r["exits"] == {"rig": 0, "controller": 0}, r.get("stderr")
    why = r["idle_causes"]["causes"]
    # the stop took samples from the controller: each of them the rig took from a plan,
    # idled while itself late (a fresh clone's run had the rig away over the whole stop:
    # 'planned >= 2' was a count the machine decides), or idled for a link the record names
    assert r["planned_in_window"] + r["idled_late_in_window"] + sum(why.values()) >= 2, \
        r["timeline_ms"]
    assert why["ignored"] == 0 and why["within_allowance"] == 0, r["idle_causes"]
    assert sum(why.values()) == r["idled_in_window"], r["idle_causes"]
    # the machine stalled the loop if a link overran its allowance on the way of an idled
    # sample, if the rig itself was late over a period in the window, or if the rig idled
    # before the stop began (the controller was late already, and the stop on top of it
    # takes it past the plans' reach: a hold for a late sample after SIGCONT)
    stalled = why["controller"] + why["rig"] + why["gateway_to_controller"] \
        + why["gateway_to_rig"] + r["idled_late_in_window"] \
        + sum(1 for e in r["timeline_ms"] if e[1] == "rig" and e[0] < 0
              and e[3].startswith("idle ("))
    holds = [e for e in r["timeline_ms"] if e[1] == "controller" and "HOLD" in e[3]
             and 0 <= e[0] <= window * 1e3 + 20]
    if not stalled:
        assert not holds, r["timeline_ms"]
    else:  # the machine's stall went past the plans: a hold for a late sample, then RUN
        assert {e[3] for e in holds} <= {"HOLD (late_sample)", "HOLD (sample_timeout)",
                                         "HOLD (rig_idled)"}, r["timeline_ms"]
    assert r["recovered"]


def test_dropped_frames_are_noticed_by_both_nodes():
    r = _run("drop")
    assert r["controller_detection_stream_samples"] <= WITHIN
    assert r["rig_detection_stream_samples"] <= WITHIN
    assert r["rejected"]["controller"].get("counter_skip", 0) > 0
    assert r["rejected"]["rig"].get("counter_skip", 0) > 0


def test_corrupted_frames_are_all_rejected_by_crc():
    r = _run("corrupt")
    # (a CI run: 2.12 periods of wall time, the controller away 4 ms; 1 in the stream)
    assert r["controller_detection_stream_samples"] <= WITHIN
    # the controller holds for the bad CRC (its first reaction may be another: a slow
    # day's stream stalled past the timeout first, and the rig's may come before it)
    assert "e2e_error" in r["controller_holds_in_window"], r["timeline_ms"]
    # every flipped bit is caught: one bad_crc per corrupted frame, each way
    assert r["rejected"]["controller"]["bad_crc"] == r["injected"]["to_ctl:corrupt"]
    assert r["rejected"]["rig"]["bad_crc"] == r["injected"]["to_rig:corrupt"]


def test_replayed_frames_are_rejected():
    r = _run("replay")
    assert r["controller_detection_stream_samples"] <= WITHIN
    for node, way in (("controller", "to_ctl"), ("rig", "to_rig")):
        rej = r["rejected"][node]
        # each old frame fails its counter (or, if that happened to fit, its sample)
        assert (rej.get("counter_skip", 0) + rej.get("counter_repeat", 0)
                + rej.get("stale", 0)) >= r["injected"][f"{way}:replay"]


def test_delayed_frames_are_bridged_by_the_plans():
    """Every frame 3 ms late each way: each command comes after its own sample, and the
    rig applies the plans the late commands carry (about 3 samples old), not idle."""
    r = _run("delay")
    assert r["rig_detection_stream_samples"] <= WITHIN
    # how many of the window's samples a plan covered is the machine's (a slow day had
    # the controller so late that 881 commands came late and only 53 samples were on a
    # plan): that the plans were used, and why every other sample idled, is the test's
    # ... unless the machine had the rig itself late over most of the window (a slow
    # day's CI run: 203 of its 250 samples, no plan then to apply; 548 commands late)
    window = round(Fault("delay").window_s / HIL_TS)
    assert r["late_commands"] > 0, r["timeline_ms"]
    assert r["planned_in_window"] > 0 or r["idled_late_in_window"] > window // 2, \
        r["timeline_ms"]
    # a sample the plans did not cover is the platform's only if a process on its way
    # overran its allowance (a 3 ms hold each way leaves 5.7 ms for the rest): the rig
    # never idles with a covering plan in its mailbox, and never with every link on time.
    # (How many stalls a loaded machine has is not this test's to bound: a CI run of a
    # 2-core VM saw 30 idled beside 47 while the rig itself was late; without plans each
    # of the ~250 samples of the window would idle.)
    why = r["idle_causes"]["causes"]
    assert why["ignored"] == 0 and why["within_allowance"] == 0, r["idle_causes"]
    assert sum(why.values()) == r["idled_in_window"]


def test_foreign_frames_are_rejected_and_counted_without_a_hold():
    r = _run("foreign")
    assert r["rejected"]["controller"]["bad_dlc"] == r["injected"]["to_ctl:wrong_dlc"]
    assert r["rejected"]["rig"]["bad_dlc"] == r["injected"]["to_rig:wrong_dlc"]
    assert r["injected"]["to_ctl:unknown_id"] > 100  # dropped by the receive filter


def test_a_flood_crashes_nothing_and_the_run_recovers():
    r = _run("flood")
    assert r["injected"]["bus:flood"] > 1000


def test_a_gain_request_flood_is_dropped_counted_and_quiet():
    """Random frames on the gain-request id at the flooder's full rate (they once took the
    loop's GIL for 33-40 ms and wrote a log line each): the gain
    service hands on at most a transfer's rate, answers nothing malformed
    and logs a few lines. (What the flood costs the loop's deadlines is a benchmark
    figure, not asserted here: docs/operations.md, "Fault injection"; the kernel filter
    that keeps it off the loop's and the rig's sockets is tests/unit/test_bus.py's.)"""
    r = _run("gain-flood")
    sent = r["injected"]["bus:gain_flood"]
    assert sent > 2000
    g = r["gain_requests"]
    handed_on = sent - g["dropped_frames"]["rate"]
    # at most a transfer's rate (2000/s) plus one burst reaches the gain service
    assert handed_on <= 2000 * 0.5 + 64 + 50, g
    assert g["refused"] == {}                        # nothing answered: all malformed
    assert r["gain_log_lines"] <= 12, r["gain_log_lines"]  # was one a frame: 33 000
    assert r["state"] == "RUN (no state change)"  # nothing the controller reacts to


def test_a_chamber_fault_is_declared_and_isolated_in_run():
    """A dead chamber in the rig's physics (its LPV stuck open): nothing on the wire
    changes; the controller's health monitor names that chamber within a few revolutions
    of the fault (3 strokes offline; in real time the monitor may give samples up to the
    loop), isolates it and stays in RUN, and declares no other."""
    r = _run("chamber")
    assert r["start_sample"] >= 1500
    assert r["detected_by"] == "controller", r["timeline_ms"]
    assert [(e["bank"], e["index"]) for e in r["chambers_failed"]] == [("piston", 3)], {
        k: r[k] for k in ("chambers_failed", "health_skipped", "holds", "applied",
                          "steal_share", "wall_s")}
    # within its window (2 s): 3 strokes offline; in real time on a loaded machine the
    # monitor gives up samples the loop needs, each a stroke's length it does not judge
    # (a CI-like run: 214 samples; alone: 50)
    assert 0 < r["controller_detection_stream_samples"] <= 1000
    assert r["state"].startswith("RUN (piston 3 declared failed")
    assert r["end_state"] == "RUN" and r["controller_holds_in_window"] == []


def test_fault_command_prints_a_row_per_fault(tmp_path):
    """The CLI: ``ddhcd loopback --fault KIND --json`` prints the row, exit 0 when it
    recovered; an unknown kind is refused by the argument parser."""
    out = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "loopback", "--fault",
                          "kill-controller", "--duration", str(DURATION_S), "--json"],
                         capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    row = json.loads(out.stdout)
    assert row["fault"] == "kill-controller" and row["recovered"] is True
    bad = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "loopback", "--fault",
                          "unplug"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "invalid choice" in bad.stderr


def test_every_kind_has_a_test():
    """The kinds this module's tests run (``_run(KIND)``, ``Fault(KIND, ...)`` and the
    kinds a test is parametrized with), read from its source: every kind of the registry
    is one of them."""
    import ast

    tested = set()
    for node in ast.walk(ast.parse(Path(__file__).read_text())):
        if not isinstance(node, ast.Call):
            continue
        name = getattr(node.func, "id", getattr(node.func, "attr", ""))
        if name in ("_run", "Fault") and node.args and isinstance(node.args[0], ast.Constant):
            tested.add(node.args[0].value)
        if name == "parametrize" and len(node.args) == 2 and getattr(
                node.args[0], "value", None) == "kind":
            tested |= {e.value for e in node.args[1].elts}
    assert set(KINDS) <= tested, sorted(set(KINDS) - tested)
