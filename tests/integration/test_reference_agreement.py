"""The fixed-step kernel against the stiff reference solver (scipy's Radau through the
angle events): the same 0.2 s of all 40 chambers pumping and motoring, integrated both
ways. Tens of seconds, so in the integration tier; the valve law at the events has one source
(``kernel.angle_event``), so this checks the integration (docs/model.md).
"""

from __future__ import annotations

import pytest

from plant_emulator import kernel as K
from plant_emulator.model import Plant

pytestmark = pytest.mark.offline  # runs no node in real time

#: the reference's relative tolerance here: its totals, position and pressures lie
#: within 2e-7 of those at its default 1e-7 (0.06 s of all 40 chambers), 25 000 times
#: inside what these tests assert (5e-3), in half the time (the default stays for
#: ``plant-emulator bench``, whose figure it is)
REF_RTOL = 1e-4


@pytest.mark.parametrize(("law", "valves"), [("karnopp", "physical"), ("tanh", "paper")])
def test_fixed_step_agrees_with_reference_solver(law, valves):
    """0.2 s with all 40 chambers active through both integrators, with the
    default rig (Karnopp friction, the physical valves) and the paper's (tanh, one valve
    time): the kernel decides Karnopp's stick per step and steps each poppet pushed open
    by its force balance semi-implicitly, the reference has the stick band and the
    poppets as states of the stiff ODE; the two must agree."""
    from ddhcd_rt.config.params import load_params
    from plant_emulator.openloop import alternating_decisions
    from plant_emulator.stiff_reference import ReferenceSolver

    params = load_params(overrides={"simulation": {"friction_law": law},
                                    "valves": {"model": valves}})
    pl = Plant(params)
    n = round(0.2 / pl.sample_period_s)
    for k in range(n):
        pl.apply_sample_decisions(k + 1, *alternating_decisions(k + 1))
        pl.advance_samples(1)
    ref = ReferenceSolver(params, rtol=REF_RTOL).run(n * pl.sample_period_s,
                                                     alternating_decisions)
    t = pl.totals()
    assert t["pump_strokes"] > 90 and t["motor_strokes"] > 90  # one of each per sample
    for key in ("volume_piston_bank_m3", "volume_rod_bank_m3"):
        assert t[key] == pytest.approx(ref[key], rel=0.005), key
    # energy: 3 %. Known open defect (docs/model.md, "Known limits"): the reference gives
    # motor strokes after the first revolution 0.8 % less energy; the kernel is invariant
    assert t["shaft_energy_j"] == pytest.approx(ref["shaft_energy_j"], rel=0.03)
    assert pl.mech[K.X] == pytest.approx(ref["position_m"], abs=1e-4)
    assert pl.mech[K.PP] == pytest.approx(ref["pressure_piston_pa"], abs=0.5e5)
    assert pl.mech[K.PR] == pytest.approx(ref["pressure_rod_pa"], abs=0.5e5)


def test_chamber_faults_and_a_specimen_agree_with_the_reference_solver():
    """Each chamber its own (a specimen's displacements, leakages, valve times and
    delays) and one fault of each kind from the start, in both integrators: a stuck LPV,
    a stuck HPV (pumping against its relief), a slow and a leaking chamber. The banks'
    volumes, the position and the pressures must agree as without faults, and the faults
    must have cost what they should (less volume than the healthy specimen's)."""
    from ddhcd_rt.config.params import load_params
    from plant_emulator.model import ChamberFault
    from plant_emulator.openloop import alternating_decisions
    from plant_emulator.specimen import Specimen
    from plant_emulator.stiff_reference import ReferenceSolver

    params = load_params()
    spec = Specimen.draw(params, 7)
    table = spec.chamber_table(params)
    faults = [ChamberFault.parse(t) for t in ("piston:2:lpv-stuck-open",
                                              "piston:9:hpv-stuck-closed", "rod:4:slow",
                                              "rod:13:leaking")]

    def plant():
        pl = Plant(params)
        pl.set_chambers(table)
        return pl

    healthy, pl = plant(), plant()
    for f in faults:
        pl.add_fault(f)
    n = round(0.08 / pl.sample_period_s)   # two revolutions: every chamber strokes
    for p in (healthy, pl):
        for k in range(n):
            p.apply_sample_decisions(k + 1, *alternating_decisions(k + 1))
            p.advance_samples(1)
    solver = ReferenceSolver(params, rtol=REF_RTOL)
    solver.plant.set_chambers(table)
    for f in faults:
        solver.plant.add_fault(f)
    ref = solver.run(n * pl.sample_period_s, alternating_decisions)
    t, h = pl.totals(), healthy.totals()
    for key in ("volume_piston_bank_m3", "volume_rod_bank_m3"):
        assert t[key] == pytest.approx(ref[key], rel=0.005), key
        assert abs(t[key]) < abs(h[key])              # the faults cost delivery
    assert pl.mech[K.X] == pytest.approx(ref["position_m"], abs=1e-4)
    assert pl.mech[K.PP] == pytest.approx(ref["pressure_piston_pa"], abs=0.5e5)
    assert pl.mech[K.PR] == pytest.approx(ref["pressure_rod_pa"], abs=0.5e5)
