"""The compiled law in the closed loop: a minute of the lock-step loop (the rig's
measurement of sample k in, the decisions for k + 1 out, as ``ddhcd loopback
--lockstep`` and ``simulate(wire=True)`` run it: tests/integration/test_hil.py holds
them equal), the compiled law driving the plant and the pure-Python law it stands in
for beside it on the same measurements: every decision, and every plan it would send,
the same."""

from __future__ import annotations

import pytest

from ddhcd_rt.control import law as L
from ddhcd_rt.control.law import Sample
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.wire import protocol as P
from plant_emulator.specimen import RigSetup

SECONDS = 60.0


@pytest.mark.offline   # lock-step: no node in real time
@pytest.mark.skipif(L._LAWCORE is None, reason=L.LAWCORE_WHY)
def test_a_lockstep_minute_decides_and_plans_alike_with_either_law(params, gains):
    compiled = make_controller(params, gains, None, law="compiled")
    python = make_controller(params, gains, None, law="python")
    rig = RigSetup()
    plant = rig.plant(params)
    sensors = rig.sensors(rig.rig_params(params))
    codec = P.Codec()
    h = params.hil.plan_horizon
    n = round(SECONDS / params.ddm.sample_period_s)
    moved = set()
    for k in range(n):
        m = sensors.read(plant.measure())
        # as the controller receives it: through the DBC's resolution
        p = codec.decode(codec.pressure(k, m.pressure_piston_pa, m.pressure_rod_pa, 0))
        x = codec.decode(codec.position(k, m.position_m, 0)).signals["Position"] * 1e-3
        s = Sample(m.sample, p.signals["PressurePiston"] * 1e5,
                   p.signals["PressureRod"] * 1e5, x)
        dc, dp = compiled.step(s), python.step(s)
        assert dc[:5] == dp[:5], k
        assert compiled.plan(h) == python.plan(h), k
        compiled.prefetch(k + h)
        python.prefetch(k + h)
        plant.set_decision(0, dc.chamber_piston, dc.mode_piston)
        plant.set_decision(1, dc.chamber_rod, dc.mode_rod)
        moved.update((dc.mode_piston, dc.mode_rod))
        plant.advance_samples(1)
    assert moved == {-1, 0, 1}          # it pumped, idled and motored
    assert compiled.saturated == python.saturated
    assert abs(compiled.r - python.r) == 0.0
