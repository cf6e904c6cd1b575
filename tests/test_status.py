"""``ddhcd status`` reads both nodes from their heartbeat and info frames."""

from __future__ import annotations

import can

from ddhcd_rt import protocol as P
from ddhcd_rt.status import StatusListener, table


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
    ]
    li = StatusListener(bus=None)
    for i, m in enumerate(frames):
        assert not li.complete(), i
        li.feed(m)
    assert li.complete() and li.bad_frames == 1
    ctl, rig = li.nodes["controller"], li.nodes["rig"]
    assert ctl == {"state": "HOLD", "reason": "e2e_error", "uptime_s": 12, "holds": 3,
                   "samples": 6000, "deadline_misses": 1, "e2e_rejected": 4,
                   "sample_timeouts": 2, "send_errors": 0, "gains_id": "51aecccc85fc"}
    assert rig == {"state": "RUN", "uptime_s": 13, "rejected_frames": 0, "samples": 6100,
                   "missing_commands": 2, "late_commands": 0, "bad_commands": 0,
                   "lateness_max_us": 250, "send_errors": 5}
    assert "51aecccc85fc" in table({"controller": ctl, "rig": rig})
