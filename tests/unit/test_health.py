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
    # the change test: two weak strokes, and the third decided meanwhile
    assert 2 <= h["detection_delay_strokes"]["piston:3"] <= 3
    assert "better than any other explanation" in e["reason"]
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


def test_the_balance_noise_model_matches_the_sensors_noise(params):
    """``delivered``'s variance is what the pressure and position noise do to the balance:
    on a moving piston the observed spread of the noisy balance around the clean one is
    within a factor of 1.5 of the predicted one (the piston side: the oil moves the
    piston), and near a still line it is the orifice law's (the rod side: larger)."""
    rng = np.random.default_rng(7)
    clean = ChamberHealth(params, stroke_profiles(params))
    noisy = ChamberHealth(params, stroke_profiles(params))
    sp, sx = params.sensors.pressure_noise_pa, params.sensors.position_noise_m
    clean.p_acc, noisy.p_acc = [90e5, 45e5], [90e5, 45e5]
    d, v = [], []
    prev = None
    for k in range(3000):
        t = k * clean.ts
        x = 0.1 + 0.03 * math.sin(2 * math.pi * 0.5 * t)
        p = (90e5 + 3e5 * math.sin(2 * math.pi * 3 * t), 45e5 + 0.2e5 * math.sin(t))
        pn = (p[0] + rng.normal(0, sp), p[1] + rng.normal(0, sp))
        xn = x + rng.normal(0, sx)
        if prev is not None:
            y0, _ = clean.delivered(prev[0], prev[1], x, p)
            y1, var = noisy.delivered(prev[2], prev[3], xn, pn)
            d.append([y1[0] - y0[0], y1[1] - y0[1]])
            v.append(var)
        prev = (x, p, xn, pn)
    d, v = np.array(d[100:]), np.array(v[100:])
    ratio = d.var(axis=0) / v.mean(axis=0)
    assert 1 / 1.5 < ratio[0] < 1.5
    assert 1 / 3 < ratio[1] < 3
    assert v[:, 1].mean() / clean.vd[1] ** 2 > 4 * v[:, 0].mean() / clean.vd[0] ** 2


@pytest.mark.parametrize("settle, judged", [(40, False), (0, True)])
def test_strokes_right_after_a_change_of_mode_are_not_judged(params, settle, judged):
    """A stroke decided within ``settle`` samples of its bank's change of mode is not held
    against its chamber (the first strokes each way read low alike); past it, the same
    stroke that delivered nothing counts as weak."""
    h = ChamberHealth(params, stroke_profiles(params), settle=settle, company=0)
    h.update(0, 80e5, 45e5, 0.1, (IDLE, IDLE))
    h.update(1, 80e5, 45e5, 0.1, (PUMP, IDLE))
    # the cylinder stands still: the stroke delivered nothing
    for k in range(2, 2 + h.L + 2):
        h.update(k, 80e5, 45e5, 0.1, (IDLE, IDLE))
    assert h.count[0].sum() == 1
    assert h.weak[0].sum() == (1 if judged else 0)


def test_one_good_probe_does_not_bring_a_chamber_back_two_do(params):
    h = ChamberHealth(params, stroke_profiles(params), probes=2)
    h.failed[0, 3] = True
    h.theta[0, 3] = 0.0
    h._ref[0] = h._now[0] = 1.0
    assert h._probe_result(0, 3, 1.0, 100) == []
    assert h.failed[0, 3] and h.good[0, 3] == 1
    assert h._probe_result(0, 3, 0.2, 120) == []          # a weak one starts again
    assert h.good[0, 3] == 0 and h.theta[0, 3] == pytest.approx(0.3 * 0.2)
    h._probe_result(0, 3, 0.95, 140)
    out = h._probe_result(0, 3, 0.9, 160)
    assert [(e.index, e.recovered) for e in out] == [(3, True)] and not h.failed[0, 3]
