"""The fault runner's row from the nodes' summaries: what counts as a node's reaction to
the fault. A rig stall (samples it idled while it was itself over a period late) in the
window is the machine's, not a detection: a CI run of the corrupt fault took one as the
row's state ("idle (the rig itself late)") before the controller's HOLD (e2e_error)."""

from __future__ import annotations

from ddhcd_rt.ops.faults.kinds import REGISTRY, Fault
from ddhcd_rt.ops.faults.runner import row

TS = 0.002


def _summaries(events):
    t0 = 10.0
    gw = {"start_sample": 500, "t_start": t0, "t_end": t0 + 0.5, "injected": {},
          "first_hit": {"to_ctl": (t0 + 0.003,), "to_rig": (t0 + 0.001,)},
          "drift_mm": None, "creep_mm": None, "error": None}
    cs = {"transitions": [[-1, "READY", "waiting_for_stream"], [2, "RUN", "none"],
                          [504, "HOLD", "e2e_error"], [510, "RUN", "none"]],
          "transition_t": [0.0, 0.1, t0 + 0.0045, t0 + 0.02],
          "rejected_frames": {"bad_crc": 3}, "max_position_error_m": 1e-4, "holds": 1,
          "compute_us": {}, "samples_run": 1000, "resyncs": 0}
    rs = {"command_events": [(k, kind, t0 + dt) for k, kind, dt in events],
          "rejected_frames": {}, "missing_commands": 0,
          "applied": {"fresh": 990, "idled": 0, "planned": 0}, "late_commands": 0,
          "bad_commands": 0, "samples": 1000}
    return gw, rs, cs


def _row(events):
    gw, rs, cs = _summaries(events)
    return row(REGISTRY["corrupt"](Fault("corrupt")), gw, rs, cs, ts=TS, rig_exit=0,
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
