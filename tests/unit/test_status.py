"""``ddhcd status`` reads both nodes from their heartbeat and info frames."""

from __future__ import annotations

import can

from ddhcd_rt.ops.status import StatusListener, table
from ddhcd_rt.wire import protocol as P


def test_listener_assembles_both_nodes_from_their_frames():
    c = P.Codec()
    frames = [
        c.encode(P.CTRL_STATUS, {"State": P.STATE["HOLD"], "Reason": P.REASON["e2e_error"],
                                 "Rejected": 4, "DeadlineMisses": 1, "GainsId": 0x51}),
        c.encode(P.RIG_STATUS, {"State": P.RIG_STATE["RUN"], "LateCommands": 0,
                                "MissingCommands": 2, "BadCommands": 0}),
        c.encode(P.CTRL_INFO, {"Mux": 0, "UptimeS": 12, "Holds": 3}),
        c.encode(P.CTRL_INFO, {"Mux": 1, "SamplesRun": 6000, "DeadlineMisses": 1}),
        c.encode(P.CTRL_INFO, {"Mux": 2, "E2ERejected": 4, "SampleTimeouts": 2, "SendErrors": 0}),
        c.encode(P.CTRL_INFO, {"Mux": 3, "GainsId": 0x51AECCCC85FC}),
        c.encode(P.RIG_INFO, {"Mux": 0, "UptimeS": 13, "RejectedFrames": 0}),
        c.encode(P.RIG_INFO, {"Mux": 1, "Samples": 6100, "MissingCommands": 2}),
        c.encode(P.RIG_INFO, {"Mux": 2, "LateCommands": 0, "BadCommands": 0}),
        can.Message(arbitration_id=P.RIG_INFO, data=b"\x03", is_extended_id=False),  # bad DLC
        c.encode(P.RIG_INFO, {"Mux": 3, "LatenessMaxUs": 250, "SendErrors": 5}),
        *(c.encode(P.CTRL_INFO, {"Mux": m, **P.reject_group(m, {"bad_crc": 3, "stale": 1})})
          for m in (4, 5, 6)),
        *(c.encode(P.RIG_INFO, {"Mux": m, **P.reject_group(m, {"bad_dlc": 2})})
          for m in (4, 5, 6)),
        c.encode(P.CTRL_INFO, {"Mux": 7, "FailedPiston": 0b1001, "FailedRod": 0}),
        c.encode(P.RIG_INFO, {"Mux": 7, "FreshCommands": 6080, "IdledSamples": 3}),
        c.encode(P.RIG_INFO, {"Mux": 8, "PlannedAge1": 11, "PlannedAge2": 4, "PlannedAge3": 1}),
        c.encode(P.RIG_INFO, {"Mux": 9, "PlannedAge4": 1, "PlannedAge5": 0, "PlannedAge6": 0,
                              "PlannedAge7": 0}),
    ]
    li = StatusListener(bus=None)
    for i, m in enumerate(frames):
        assert not li.complete(), i
        li.feed(m)
    assert li.complete() and li.bad_frames == 1
    ctl, rig = li.nodes["controller"], li.nodes["rig"]
    by_class = {k: ctl.pop(k) for k in list(ctl) if k.startswith("rejected.")}
    assert by_class == {f"rejected.{k}": {"bad_crc": 3, "stale": 1}.get(k, 0)
                        for k in P.REJECT_SIGNALS}
    assert {k: rig.pop(k) for k in list(rig) if k.startswith("rejected.")} == {
        f"rejected.{k}": 2 if k == "bad_dlc" else 0 for k in P.REJECT_SIGNALS}
    assert ctl == {"state": "HOLD", "reason": "e2e_error", "uptime_s": 12, "holds": 3,
                   "samples": 6000, "deadline_misses": 1, "e2e_rejected": 4,
                   "sample_timeouts": 2, "send_errors": 0, "gains_id": "51aecccc85fc",
                   "failed_piston": "0,3", "failed_rod": "none"}
    assert rig == {"state": "RUN", "uptime_s": 13, "rejected_frames": 0, "samples": 6100,
                   "missing_commands": 2, "late_commands": 0, "bad_commands": 0,
                   "lateness_max_us": 250, "send_errors": 5, "fresh_commands": 6080,
                   "idled_samples": 3, "planned_age_1": 11, "planned_age_2": 4,
                   "planned_age_3": 1, "planned_age_4": 1, "planned_age_5": 0,
                   "planned_age_6": 0, "planned_age_7": 0}
    assert "51aecccc85fc" in table({"controller": ctl, "rig": rig})


def test_both_nodes_send_their_rejections_by_class(params, gains, fake_bus):
    """What the nodes really send: every class counter reaches ``ddhcd status``."""
    from collections import Counter

    from ddhcd_rt.runtime.node import ControllerNode
    from ddhcd_rt.runtime.service import make_controller
    from plant_emulator.rig import RigNode

    g = gains
    node = ControllerNode(make_controller(params, g, None), fake_bus(), hil=params.hil,
                          sample_period_s=params.ddm.sample_period_s)
    rig = RigNode(params, fake_bus(), realtime=False, duration_s=0.01)
    want = Counter({c: i + 1 for i, c in enumerate(P.REJECT_SIGNALS)})
    node.rx.rejected.update(want)
    rig.rx.rejected.update(want)
    li = StatusListener(bus=None)
    for _ in range(max(node.info_groups, rig.info_groups)):
        node.info()
        li.feed(rig.info_frame())
    for m in node.bus.sent:
        li.feed(m)
    for who in ("controller", "rig"):
        got = {k[len("rejected."):]: v for k, v in li.nodes[who].items()
               if k.startswith("rejected.")}
        assert got == dict(want), who
    node.bus.shutdown()
    rig.bus.shutdown()


def test_heartbeats_hold_counters_that_outgrew_their_field(params, gains, fake_bus):
    """A flood of foreign frames (the controller) or an hour without commands (the rig)
    outgrows a heartbeat's 16-bit counter: the frame reads the field's maximum, the INFO
    groups the full count, and neither node stops on an encode error."""
    from ddhcd_rt.runtime.node import ControllerNode
    from ddhcd_rt.runtime.service import make_controller
    from plant_emulator.rig import RigNode

    node = ControllerNode(make_controller(params, gains, None), fake_bus(), hil=params.hil,
                          sample_period_s=params.ddm.sample_period_s)
    rig = RigNode(params, fake_bus(), realtime=False, duration_s=0.01)
    node.rx.rejected["foreign_id"] = 70_000
    node.sup.deadline_misses = 12
    rig.stats.missing, rig.stats.late = 65_548, 3
    node.heartbeat()
    rig.heartbeat()
    c = P.Codec()
    hb = c.decode(node.bus.sent[-1]).signals
    assert (hb["Rejected"], hb["DeadlineMisses"]) == (65535, 12)
    rb = c.decode(rig.bus.sent[-1]).signals
    assert (rb["MissingCommands"], rb["LateCommands"], rb["BadCommands"]) == (65535, 3, 0)
    info = {}
    for _ in range(rig.info_groups):
        d = c.decode(rig.info_frame())
        info.update(d.signals)
    assert info["MissingCommands"] == 65_548
    node.bus.shutdown()
    rig.bus.shutdown()
