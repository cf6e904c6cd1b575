"""What a person reads of ``ddhcd loopback``: about ten rounded lines with units and a
verdict, and an exit code that tells a run that met its targets (0) from one that worked
and missed one (``MISSED_TARGET_EXIT``) and one that did not work (1)."""

from __future__ import annotations

import re

from ddhcd_rt.ops.loopback import MISSED_TARGET_EXIT, judge, summary_lines, verdict


def _run(*, idled=0, rms=1.1e-4, offline=1.1e-4, latency_p99=180.0, compute_p99=60.0,
         transitions=None, rig_exit=0, samples=5000, mode="realtime"):
    trans = transitions if transitions is not None else [
        (-1, "READY", "waiting_for_stream"), (2, "RUN", "none"),
        (5001, "HOLD", "sample_timeout"), (5001, "HOLD", "shutdown")]
    out = {"bus": "udp_multicast:239.255.1.2", "bus_choice": "no vcan0 here",
           "mode": mode, "duration_s": 10.0, "wall_s": 10.4, "samples": samples,
           "first_run_sample": 2,
           "applied": {"fresh": samples - idled - 30, "planned": 30, "idled": idled,
                       "idled_while_the_rig_was_late": 0, "before_a_controller": 1},
           "deadline_misses": idled,
           "command_latency_us": {"p50": 120.23456, "p99": latency_p99},
           "controller_compute_us": {"p50": 41.0, "p99": compute_p99},
           "rms_position_error_m": rms, "offline_rms_position_error_m": offline,
           "max_position_error_m": 2.5e-4, "max_pressure_error_bar": 3.14159,
           "rejected_frames": {"controller": {}, "rig": {"stale": 2}},
           "bus_load": {"500000": 0.6048, "1000000": 0.3024},
           "controller": {"transitions": trans, "samples_run": samples},
           "timing_floor": False, "rig_exit": rig_exit, "controller_exit": 0,
           "worked": rig_exit == 0 and samples > 0}
    out["ok"] = out["worked"]
    return judge(out)


def test_a_run_that_met_its_targets_reads_ok_in_about_ten_lines():
    out = _run()
    text, code = verdict(out)
    assert code == 0 and text.startswith("OK")
    lines = summary_lines(out)
    assert len(lines) <= 12 and lines[0].startswith("verdict") and "OK" in lines[0]
    body = "\n".join(lines)
    assert "RMS 0.110 mm (offline 0.110 mm, +0.0 %)" in body
    # a difference that rounds to nothing reads +0.0, never -0.0
    lower = "\n".join(summary_lines(_run(rms=1.1e-4 - 1e-12, offline=1.1e-4)))
    assert "+0.0 %" in lower and "-0.0" not in lower
    assert "command p50 120 us, p99 180 us" in body
    assert "pressure max 3.1 bar" in body and "60 % at 500 kbit/s" in body
    assert "rig: stale 2" in body
    # no raw dumps, no long floats
    assert not re.search(r"[{}\[\]]", body.replace("(the whole record: --json)", ""))
    assert not re.search(r"\d\.\d{4,}", body)
    # the hold on the end of the rig's stream is not the run's
    assert re.search(r"^holds\s+none$", body, re.M)


def test_a_degraded_run_does_not_pass_silently():
    """5 idled samples and a hold for a late sample, tracking at 0.60 mm against 0.11 mm
    offline: the verdict names each missed target with its figure, the exit code is not
    0, and the hold is counted by reason."""
    out = _run(idled=5, rms=6.0e-4, offline=1.1e-4, transitions=[
        (-1, "READY", "waiting_for_stream"), (2, "RUN", "none"),
        (900, "HOLD", "late_sample"), (905, "RUN", "none"),
        (5001, "HOLD", "sample_timeout"), (5001, "HOLD", "shutdown")])
    text, code = verdict(out)
    assert code == MISSED_TARGET_EXIT and code not in (0, 1, 2, 3)
    assert text.startswith("MISSED")
    assert "idled samples 5 > 0" in text
    assert "RMS against offline 445.5 % > 2.0 %" in text
    body = "\n".join(summary_lines(out))
    assert re.search(r"^holds\s+late_sample 1$", body, re.M)
    assert "idled 5" in body


def test_a_run_that_did_not_work_says_why_and_exits_1():
    out = _run(rig_exit=1, samples=0)
    text, code = verdict(out)
    assert code == 1 and text.startswith("FAILED") and "rig exited 1" in text
    assert "the rig ran no sample" in text


def test_a_lockstep_run_has_no_timing_targets():
    out = _run(mode="lockstep", latency_p99=5000.0, compute_p99=900.0)
    assert verdict(out) == ("OK: worked and met its targets", 0)


def test_absolute_timing_over_its_targets_is_this_machines_and_said():
    """Command latency and controller time over the absolute targets (what a VM's floor
    is for any law) are said in the verdict as this machine's timing; the exit code
    follows the tracking targets, which were met."""
    out = _run(latency_p99=701.0, compute_p99=342.0)
    text, code = verdict(out)
    assert code == 0 and text.startswith("OK")
    assert "this machine's timing" in text and "command latency p99 701 us > 250 us" in text
    assert out["ok"] is False and set(out["targets_missed"]) == {
        "command_latency_p99_us", "controller_time_p99_us"}   # the JSON keeps them all


def test_a_host_that_stole_the_run_is_named():
    out = _run(idled=3)
    out["steal_share"] = 0.31
    text, code = verdict(out)
    assert code == MISSED_TARGET_EXIT and "the host took 31 % of the CPUs' time" in text
    body = "\n".join(summary_lines(out))
    assert re.search(r"^platform\s+the host took 31\.0 %", body, re.M)


def test_steal_is_read_from_the_kernels_cpu_line(tmp_path):
    from ddhcd_rt.core.rt import cpu_ticks, steal_share

    f = tmp_path / "stat"
    f.write_text("cpu  100 0 50 800 10 0 5 35 0 0\ncpu0 1 2 3\n")
    a = cpu_ticks(str(f))
    assert a == (35, 1000)
    f.write_text("cpu  200 0 100 1500 20 0 10 170 0 0\n")
    b = cpu_ticks(str(f))
    assert steal_share(a, b) == (170 - 35) / (2000 - 1000)
    assert cpu_ticks(str(tmp_path / "none")) is None and steal_share(None, b) is None


def test_a_healthy_chamber_declared_failed_misses_a_target_and_is_named():
    from ddhcd_rt.ops.loopback import chamber_report
    from ddhcd_rt.runtime.summary import ControllerSummary

    declared = {"bank": "piston", "index": 4, "sample": 2100, "t_s": 4.2, "reason": "x",
                "strokes": 2}
    cs = ControllerSummary(gains_id="0", state="RUN", samples_run=1, last_sample=1,
                           chambers_failed=[declared], health="isolate")
    faulty = {"chamber_faults_started": [{"sample": 2500, "bank": "piston", "index": 4,
                                          "kind": "slow"}], "specimen": {"source": "seed 3"}}
    # declared before its fault started: false; after it: found
    assert chamber_report(cs, faulty)["false_detections"] == [declared]
    faulty["chamber_faults_started"][0]["sample"] = 2000
    assert chamber_report(cs, faulty)["false_detections"] == []
    out = _run()
    out.update(chamber_report(cs, {"specimen": {"source": "seed 3"}}))
    out = judge(out)
    text, code = verdict(out)
    assert code == MISSED_TARGET_EXIT and "had no fault 1 > 0" in text
    body = "\n".join(summary_lines(out))
    assert "piston:4 failed at 4.20 s" in body and "specimen seed 3" in body


def test_a_figure_the_run_could_not_give_is_neither_met_nor_missed():
    """A starved slow-day run timed no command (its latency percentiles None): the judge
    says so instead of stopping ``ddhcd loopback`` with a TypeError."""
    out = _run(latency_p99=None)
    t = out["targets"]["command_latency_p99_us"]
    assert t["value"] is None and t["met"] is None
    assert "command_latency_p99_us" not in out["targets_missed"]
    text, code = verdict(out)
    assert code in (0, MISSED_TARGET_EXIT)
    assert summary_lines(out)[0].startswith("verdict")
