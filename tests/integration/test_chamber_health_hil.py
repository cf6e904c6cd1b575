"""The chamber health monitor in the controller node, over the bus: the rig (with its
sensors and a chamber fault) and the node in lock-step over python-can's virtual bus. The
node learns what was applied from the rig's POSITION frames and the accumulator pressures
from its ACCUMULATOR frames, a sample behind."""

from __future__ import annotations

import threading
import uuid

import pytest

from ddhcd_rt.control.guard import ChamberGuard
from ddhcd_rt.ops.loopback import chamber_report
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.wire.bus import open_bus
from plant_emulator.model import ChamberFault
from plant_emulator.rig import RigNode
from plant_emulator.specimen import RigSetup

#: lock-step runs: no node in real time (they may run beside another test)
pytestmark = pytest.mark.offline


def _pair(params, gains, seconds: float, faults=(), seed: int = 2):
    ch = f"ddhcd-{uuid.uuid4().hex[:8]}-health"
    rig_bus, ctl_bus = open_bus(f"virtual:{ch}"), open_bus(f"virtual:{ch}")
    rig = RigNode(params, rig_bus, realtime=False, duration_s=seconds,
                  lockstep_timeout_s=2.0, rig=RigSetup(None, True, seed, tuple(faults)))
    ctl = make_controller(params, gains, None)
    node = ControllerNode(ctl, ctl_bus, hil=params.hil,
                          sample_period_s=params.ddm.sample_period_s,
                          end_after_silence_s=5.0, timeout_samples=1000, realtime=False,
                          health=ChamberGuard(ctl, params))
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("ctl", node.run()))
    t.start()
    rs = rig.run()
    # lock-step: the rig ended after the command for the sample after its last came, so
    # the controller has decided every sample; it ends at its next turn
    node.stop()
    t.join(timeout=600)   # a bound on a stuck node, not a wait: the rig's run has ended
    assert not t.is_alive()
    rig_bus.shutdown()
    ctl_bus.shutdown()
    return out["ctl"], rs, ctl


def test_the_node_finds_and_isolates_a_dead_chamber(params, gains):
    cs, rs, ctl = _pair(params, gains, 4.0, [ChamberFault.parse("piston:3:lpv-stuck-open@2")])
    rep = chamber_report(cs, rs)
    assert [(e["bank"], e["index"]) for e in rep["chambers_failed"]] == [("piston", 3)]
    assert rep["false_detections"] == []
    assert rs["chamber_faults_started"] == [{"sample": 1000, "bank": "piston", "index": 3,
                                             "kind": "lpv-stuck-open"}]
    assert 3 in ctl.isolated[0] and ctl.skipped > 0
    assert cs.health == "isolate" and cs.health_us["n"] > 1000
    assert cs.chamber_fractions["piston"][3] < 0.3


def test_a_healthy_rig_has_no_chamber_declared(params, gains):
    cs, rs, _ = _pair(params, gains, 4.0)
    assert chamber_report(cs, rs)["chambers_failed"] == []
    assert rs["sensors"] == "default" and rs["specimen"] is None
