"""``ddhcd bench --loop`` without its runs (``ops.loopbench``): the pairs interleave the
law and the floor with the order alternating, each pair's ratios are its own law / floor,
the result is their median, and the verdict names the platform where the floor itself
idled or the host stole the run."""

from __future__ import annotations

import math

import pytest

from ddhcd_rt.ops import loopbench
from ddhcd_rt.ops.loopback import MISSED_TARGET_EXIT


class FakeRuns:
    """Loopback outputs of a machine whose speed drifts run to run (``drift``: a factor
    per run) and whose law costs ``law_x`` times the floor; what was asked, in order."""

    def __init__(self, law_x=2.0, drift=(1.0, 1.5, 0.8, 1.2, 1.1, 0.9), idled_floor=0,
                 steal=0.0, fail_at=None):
        self.law_x, self.drift, self.idled_floor = law_x, drift, idled_floor
        self.steal, self.fail_at = steal, fail_at
        self.asked = []

    def __call__(self, *, duration_s, timing_floor, offline, **kw):
        i = len(self.asked)
        self.asked.append(("floor" if timing_floor else "law", duration_s, offline, kw))
        f = self.drift[i % len(self.drift)] * (1.0 if timing_floor else self.law_x)
        return {"worked": i != self.fail_at, "timing_floor": timing_floor, "samples": 500,
                "deadline_misses": self.idled_floor if timing_floor else 0,
                "controller_compute_us": {"p50": 100.0 * f, "p99": 150.0 * f},
                "command_latency_us": {"p50": 120.0 * f, "p99": 200.0 * f},
                "rig_lateness_us": {"p99": 30.0}, "steal_share": self.steal,
                "rms_position_error_m": None if timing_floor else 1e-4, "wall_s": 2.0,
                "controller": {"transitions": [
                    (0, "RUN", "stream_ok"), (9, "HOLD", "late_sample"),
                    (12, "RUN", "stream_ok"), (500, "HOLD", "sample_timeout"),
                    (500, "HOLD", "shutdown")]}}


def test_the_pairs_alternate_and_each_ratio_is_its_own_pairs():
    runs = FakeRuns(law_x=2.0)
    res = loopbench.loop_bench(3, 4.0, run=runs, bus="udp_multicast:239.1.2.3")
    kinds = [a[0] for a in runs.asked]
    assert kinds == ["law", "floor", "floor", "law", "law", "floor"]
    assert {a[1] for a in runs.asked} == {4.0} and not any(a[2] for a in runs.asked)
    assert all(a[3] == {"bus": "udp_multicast:239.1.2.3"} for a in runs.asked)
    # the machine drifts from run to run: each pair's ratio is 2 x its own runs' drift
    drift = runs.drift
    want = [2.0 * drift[0] / drift[1], 2.0 * drift[3] / drift[2], 2.0 * drift[4] / drift[5]]
    got = [r["ratios"]["controller_time_ratio_p50"] for r in res["pairs"]]
    assert got == pytest.approx(want)
    assert res["ratios"]["controller_time_ratio_p50"] == pytest.approx(sorted(want)[1])
    # the HOLDs while the stream ran, not the timeout at its end nor the shutdown
    assert res["pairs"][0]["law"]["holds"] == {"late_sample": 1}
    assert res["worked"] and res["targets_missed"] == [
        "controller_time_ratio_p50", "controller_time_ratio_p99", "command_latency_ratio_p99"]
    text, code = loopbench.verdict(res)
    assert code == MISSED_TARGET_EXIT and text.startswith("MISSED: controller_time_ratio_p50")


def test_a_law_as_cheap_as_the_floor_meets_the_targets():
    res = loopbench.loop_bench(2, 1.0, run=FakeRuns(law_x=1.1, drift=(1.0,)))
    assert res["ratios"]["command_latency_ratio_p99"] == pytest.approx(1.1)
    text, code = loopbench.verdict(res)
    assert code == 0 and res["ok"] and text.startswith("OK: controller_time_ratio_p50 1.10")


def test_a_floor_that_idles_and_a_stolen_host_are_the_platforms():
    res = loopbench.loop_bench(1, 1.0, run=FakeRuns(law_x=1.0, drift=(1.0,), idled_floor=7,
                                                    steal=0.3))
    assert res["floor_idled_samples"] == 7 and res["steal_share_max"] == 0.3
    text, code = loopbench.verdict(res)
    assert code == 0
    assert "floor runs idled 7 samples" in text and "30 % of the CPUs' time" in text


def test_a_run_that_did_not_work_fails_the_bench_and_is_named():
    res = loopbench.loop_bench(2, 1.0, run=FakeRuns(fail_at=3))
    text, code = loopbench.verdict(res)
    assert code == 1 and not res["ok"] and text == "FAILED: a run did not work (pair 2 law)"


def test_a_floor_without_a_figure_gives_no_ratio_not_a_crash():
    law = {"controller_compute_us": {"p50": 5.0, "p99": 9.0},
           "command_latency_us": {"p50": 1.0, "p99": None}}
    floor = {"controller_compute_us": {"p50": 0.0, "p99": 3.0},
             "command_latency_us": {"p50": 1.0, "p99": 2.0}}
    r = loopbench.pair_ratios(law, floor)
    assert math.isnan(r["controller_time_ratio_p50"]) and r["controller_time_ratio_p99"] == 3.0
    assert math.isnan(r["command_latency_ratio_p99"])


def _judged(law_x, floor_worked=True):
    """A loopback's result as ``loopback.judge`` makes it, and a floor run beside it."""
    from ddhcd_rt.ops.loopback import judge

    runs = FakeRuns(law_x=law_x, drift=(1.0,))
    out = runs(duration_s=1.0, timing_floor=False, offline=True)
    out.update({"mode": "realtime", "offline_rms_position_error_m": 1e-4,
                "false_detections": []})
    floor = runs(duration_s=1.0, timing_floor=True, offline=False)
    floor["worked"] = floor_worked
    return judge(out), floor


def test_with_a_floor_the_ratios_replace_the_absolute_timing_targets():
    from ddhcd_rt.ops.loopback import TIMING_TARGETS, verdict

    out, floor = _judged(law_x=2.0)
    # alone: the absolute timing targets missed are this machine's, the exit code 0
    assert set(out["targets_missed"]) == set(TIMING_TARGETS) and verdict(out)[1] == 0
    res = loopbench.with_floor(out, floor)
    assert not set(TIMING_TARGETS) & set(res["targets"])
    assert res["ratios"]["controller_time_ratio_p99"] == pytest.approx(2.0)
    assert res["floor"]["timing_floor"] and res["targets"]["idled_samples"]["met"]
    text, code = verdict(res)
    assert code == MISSED_TARGET_EXIT and not res["ok"]
    assert "controller time p50 / floor 2.00 > 1.30" in text


def test_with_a_floor_as_costly_as_the_law_the_run_is_ok_and_a_dead_floor_judges_nothing():
    from ddhcd_rt.ops.loopback import verdict

    out, floor = _judged(law_x=1.05)
    assert verdict(loopbench.with_floor(out, floor)) == ("OK: worked and met its targets", 0)
    out, floor = _judged(law_x=2.0, floor_worked=False)
    res = loopbench.with_floor(out, floor)
    assert all(math.isnan(v) for v in res["ratios"].values())
    assert res["targets"]["controller_time_ratio_p50"]["met"] is None and res["ok"]
