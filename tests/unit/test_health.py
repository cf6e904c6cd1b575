"""The chamber health monitor and the isolation of a failed chamber."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ddhcd_rt.config.params import load_params
from ddhcd_rt.control.gains import default_gains_path, load
from ddhcd_rt.control.health import ChamberHealth, stroke_profiles
from ddhcd_rt.control.law import Controller, Sample
from ddhcd_rt.core.timing import IDLE, PUMP, decision_chamber
from ddhcd_rt.ops.simulate import RigSetup, simulate
from plant_emulator.model import ChamberFault


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def gains(params):
    return load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)


def test_the_pump_profile_sums_to_a_whole_stroke(params):
    pump, motor = stroke_profiles(params)
    assert len(pump) == len(motor)
    # BDC to the pumping HPV's closing just past TDC: V_d less what re-expands after TDC
    past = math.radians(params.valves.hpv_pump_closed_deg)
    assert pump.sum() == pytest.approx(1.0 - 0.5 * (1.0 - math.cos(past)), abs=1e-9)
    assert 0.9 < motor.sum() < 0.96                        # TDC to theta_HM: eta


def test_isolated_chambers_get_no_decision_and_the_rest_meet_the_demand(params, gains):
    """The modulator with chambers removed: a decision that falls on an isolated
    chamber's slot goes to the next one, and the decisions still average to u."""
    n = params.ddm.chambers_per_bank
    ctl = Controller(gains, n, lambda t: 0.12, params.control.rod_pressure_reference_pa,
                     params.ddm.sample_period_s)
    out = [0, 0]
    for c in (0, 1, 5, 9):
        ctl.isolate(0, c)
    assert ctl.limit[0] == pytest.approx(16 / 20)
    s = Sample(0, 60e5, 45e5, 0.10)
    ctl.reset(s)
    u_sum, ub_sum, hits = 0.0, 0, 0
    for k in range(2000):
        # the piston pressure held a little low: the law keeps asking flow of the bank
        d = ctl.step(Sample(k, 58e5, 45e5, 0.10))
        u_sum += d.u_piston
        ub_sum += d.mode_piston
        if d.mode_piston != IDLE:
            out[0] += 1
            hits += decision_chamber(d.k, n, d.mode_piston) in (0, 1, 5, 9)
    assert hits == 0
    assert out[0] > 500                                 # it did ask for strokes
    assert abs(ub_sum - u_sum) <= 2.0                   # the modulator's integrator bounded
    assert ctl.skipped > 0


def test_a_probe_lets_an_isolated_chamber_stroke_once_more(params, gains):
    n = params.ddm.chambers_per_bank
    ctl = Controller(gains, n, lambda t: 0.12, params.control.rod_pressure_reference_pa,
                     params.ddm.sample_period_s)
    ctl.isolate(0, 4)
    ctl.reset(Sample(0, 58e5, 45e5, 0.1))
    ctl.probe(0, 4, until_sample=60)
    strokes = []
    for k in range(200):
        d = ctl.step(Sample(k, 58e5, 45e5, 0.1))
        if d.mode_piston == PUMP and d.chamber_piston == 4:
            strokes.append(d.k)
    assert strokes and max(strokes) <= 60


def _healthy_bank_run(params, gains, seconds, seed, specimen=None):
    return simulate(params, gains, duration_s=seconds, health="detect",
                    rig=RigSetup(specimen, True, seed, ()))


def test_no_chamber_is_declared_failed_on_a_healthy_noisy_rig(params, gains):
    res = _healthy_bank_run(params, gains, 6.0, seed=11)
    assert res.health["chambers_failed"] == []
    fr = res.health["fractions"]["piston"]
    assert min(fr) > 0.7 and max(fr) < 1.3   # every piston chamber delivers about its V_d


def test_a_dead_piston_chamber_is_found_named_and_isolated(params, gains):
    fault = ChamberFault.parse("piston:3:lpv-stuck-open@2")
    res = simulate(params, gains, duration_s=4.0, health="isolate",
                   rig=RigSetup(None, True, 5, (fault,)))
    h = res.health
    assert [(e["bank"], e["index"]) for e in h["chambers_failed"]] == [("piston", 3)]
    assert h["false_detections"] == []
    e = h["chambers_failed"][0]
    assert e["t_s"] > 2.0 and "median" in e["reason"]
    assert h["detection_delay_strokes"]["piston:3"] >= 2
    assert h["skipped_decisions"] > 0            # its slot's decisions went elsewhere
    assert h["fractions"]["piston"][3] < 0.3


def test_the_health_parameters_are_checked(params):
    with pytest.raises(ValueError, match="forgetting"):
        ChamberHealth(params, stroke_profiles(params), forgetting=1.0)


def test_a_gap_in_the_samples_drops_what_was_under_way(params):
    h = ChamberHealth(params, stroke_profiles(params))
    h.update(0, 50e5, 45e5, 0.1, (PUMP, IDLE))
    assert len(h.strokes[0]) == 1
    h.update(5, 50e5, 45e5, 0.1, (IDLE, IDLE))   # samples 1-4 missing
    assert len(h.strokes[0]) == 0
    assert np.isfinite(h.theta).all()


def test_after_a_gap_the_strokes_of_the_gap_are_not_held_against_anyone(params):
    """The node gives samples up when the loop is behind: what the strokes decided then
    deliver afterwards must neither enter the fit nor be held against a stroke."""
    h = ChamberHealth(params, stroke_profiles(params))
    for k in range(3):
        h.update(k, 50e5, 45e5, 0.1, (IDLE, IDLE))
    h.update(10, 50e5, 45e5, 0.1, (PUMP, IDLE))     # samples 3-9 given up
    # the cylinder moves with what the gap's strokes deliver: no known stroke explains it
    for k in range(11, 10 + h.L):
        h.update(k, 50e5, 45e5, 0.1 + 1e-4 * (k - 10), (IDLE, IDLE))
    assert len(h._rows[0]) == 2     # samples 1 and 2; nothing of the gap's aftermath
    h.update(10 + h.L, 50e5, 45e5, 0.1 + 1e-4 * h.L, (IDLE, IDLE))
    assert h.count.sum() == 0       # the stroke decided at 10 was not judged
    # from here on the samples count again: this one went in, and with it the batch
    # (due since sample 10) into the fit
    assert not h._rows[0] and h._due[0] == 10 + h.L + h.batch
