"""The fit of ``ddhcd identify`` on an experiment made offline (the product's law in
lock-step with the emulator's plant, the default sensor noise): the parameters the rig
was given come back, the accumulator's volume, which the data cannot tell from its
pre-charge, is reported undetermined and stays at its nameplate, and the fitted model
predicts another experiment it never saw."""

from __future__ import annotations

import pytest
from identify_data import offline_excite

from ddhcd_rt.config.params import load_params
from ddhcd_rt.ops.identify import fit as F

#: lock-step, offline: no node in real time (threads for the replays only)
pytestmark = pytest.mark.offline

CHANGED = {"cylinder.coulomb_friction_n": 1.2, "cylinder.viscous_friction_ns_per_m": 0.8,
           "accumulator.precharge_piston_pa": 1.06,
           "accumulator.line_coefficient_m3_per_s_sqrt_pa": 0.85}


def test_the_fit_recovers_the_rig_s_parameters_and_names_what_it_cannot_tell():
    base = load_params()
    over: dict = {}
    for name, f in CHANGED.items():
        sec, key = name.split(".")
        over.setdefault(sec, {})[key] = F.config_value(base, name) * f
    truth = load_params(overrides=over)
    ex = offline_excite(base, truth, seconds=2.0, seed=3)
    subset = tuple(p for p in F.PARAMETERS
                   if p.name in CHANGED or p.name == "accumulator.volume_piston_m3")
    res = F.fit(base, [ex], parameters=subset, workers=2, max_evaluations=15)
    rows = {r["name"]: r for r in res.table}
    for name in CHANGED:
        true = F.config_value(truth, name)
        assert rows[name]["value"] == pytest.approx(true, rel=0.04), name
        # its interval within the 10 % (the interval assumes the model's structure: the
        # replay's step, twice the rig's, is already a difference, so it need not hold
        # the truth to the last 0.3 %)
        assert rows[name]["determined"], name
    vol = rows["accumulator.volume_piston_m3"]
    assert not vol["determined"] and "prior" in vol["note"]
    assert vol["value"] == pytest.approx(base.accumulator.volume_piston_m3, rel=0.05)
    # another experiment (other noise, longer multisines), predicted a window ahead
    other = offline_excite(base, truth, seconds=3.0, seed=4, k0=53)
    _, fitted = F.predict(res.params, other)
    _, design = F.predict(base, other)
    assert max(fitted.pressure_piston_pa, fitted.pressure_rod_pa) < 0.3e5
    assert fitted.position_m < 0.05e-3
    assert design.position_m > 3 * fitted.position_m
    assert design.pressure_piston_pa > 2 * fitted.pressure_piston_pa
