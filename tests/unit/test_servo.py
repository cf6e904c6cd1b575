"""The servo form: references with their derivatives, the model-inverse feedforward,
the flow the banks can deliver, the gain file's version 2, the tracking it buys, and a
bumpless switch between the paper's law and the servo form."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ddhcd_rt.config.params import ConfigError
from ddhcd_rt.control.feedforward import FeedForward, demand, fit_reference
from ddhcd_rt.control.gains import GainError, gain_set_id, validate
from ddhcd_rt.control.law import Sample
from ddhcd_rt.control.model import build_model, cylinder_continuous, feedforward_section
from ddhcd_rt.control.references import position_reference, scurve_times
from ddhcd_rt.runtime.service import make_controller

pytest.importorskip("control")
from ddhcd_rt.design.lqr import design  # noqa: E402


def _ref_params(params, **kw):
    return dataclasses.replace(params, reference=dataclasses.replace(params.reference, **kw))


@pytest.mark.parametrize("name", ["sine", "move", "step"])
def test_each_reference_gives_its_own_derivatives(params, name):
    """jet(t)'s velocity, acceleration and jerk are the derivatives of its position,
    velocity and acceleration (central differences, away from the jerk's jumps)."""
    ref = position_reference(params, name)
    h = 1e-5
    for t in np.linspace(0.013, 7.9, 157):
        lo, hi = np.array(ref.jet(t - h)), np.array(ref.jet(t + h))
        num = (hi - lo)[:3] / (2 * h)
        got = np.array(ref.jet(t))[1:]
        if np.abs(hi[3] - lo[3]) > 1e-3:  # the jerk jumps here (an S-curve phase)
            continue
        assert num == pytest.approx(got, rel=1e-4, abs=1e-6), t
    assert ref.jet(0.0)[1] == pytest.approx(0.0, abs=1e-12)  # every one starts from rest


def test_the_s_curve_keeps_its_limits_and_arrives(params):
    rc = params.reference
    ref = position_reference(params, "move")
    t = np.arange(0.0, ref.period, 1e-4)
    j = np.array([ref.jet(x) for x in t])
    assert np.abs(j[:, 1]).max() <= rc.velocity_max_m_s * (1 + 1e-9)
    assert np.abs(j[:, 2]).max() <= rc.acceleration_max_m_s2 * (1 + 1e-9)
    assert np.abs(j[:, 3]).max() <= rc.jerk_max_m_s3 * (1 + 1e-9)
    half = ref.period / 2
    assert ref(half - 1e-6) == pytest.approx(rc.mean_position_m + rc.amplitude_m, abs=1e-9)
    assert ref(ref.period - 1e-6) == pytest.approx(rc.mean_position_m, abs=1e-9)
    # a short move does not reach the velocity limit: the peak velocity fits the distance
    tj, ta, tv = scurve_times(0.001, 0.04, 0.2, 2.0)
    assert tv == 0.0 and (0.001 / (2 * tj + ta)) < 0.04


def test_a_csv_reference_is_a_smoothing_spline_with_derivatives_held_after_its_end(params,
                                                                                   tmp_path):
    f = tmp_path / "r.csv"
    t = np.linspace(0, 2, 41)
    f.write_text("t_s,position_m\n" + "".join(f"{a},{0.1 + 0.02 * math.sin(math.pi * a)}\n"
                                               for a in t))
    ref = position_reference(params, str(f))
    x, v, a, _ = ref.jet(0.5)
    assert x == pytest.approx(0.12, abs=2e-4)
    assert v == pytest.approx(0.0, abs=2e-3)                  # the crest
    assert a == pytest.approx(-0.02 * math.pi ** 2, rel=0.05)
    assert ref.jet(1.0)[1] == pytest.approx(-0.02 * math.pi, rel=0.02)
    assert ref.jet(5.0)[1:] == (0.0, 0.0, 0.0) and ref(5.0) == pytest.approx(0.1, abs=2e-4)


@pytest.mark.parametrize("rod_moves", [False, True])
def test_the_feedforward_drives_the_linear_model_along_the_reference(params, rod_moves):
    """The derivation, checked: the flows q*(t) (no lead) fed to the design model's own
    continuous equations (Eq. 21 with the accumulators) from the reference's state at rest
    keep the piston on the reference and the rod pressure at its reference, held or
    moving (2 bar at 0.7 Hz: the rod side's oil term and its force on the piston)."""
    model = build_model(params)
    ff_sec = feedforward_section(params, model, coulomb=False)
    ff_sec["lead_s"] = 0.0
    ref = position_reference(params, "sine")
    p0 = params.control.rod_pressure_reference_pa
    w = 2 * math.pi * 0.7

    def rod(t):
        return p0 + 2e5 * math.sin(w * t), 2e5 * w * math.cos(w * t)

    ff = FeedForward(ff_sec, ref, (1.0,) * 6, p0, model.ts, rod if rod_moves else None)

    def pr(t):
        return rod(t)[0] if rod_moves else p0
    A, B = cylinder_continuous(params, model.x_lin, True)
    # (the generator's oil volumes follow x, the linear model's stay at x_lin: the oil
    # term is ~1 % of the flow, the accumulators' and the piston's are the rest)
    x0 = np.array(ff.reference_state(0), dtype=float)

    def q(t):
        return np.array(ff._flows(t, _acc_at(t))[:2])

    def _acc_at(t):
        return np.array(ff.reference_state(int(round(t / model.ts))))[4:6]

    def rhs(t, x):
        return A @ x + B @ q(t)

    sol = solve_ivp(rhs, (0.0, 2.5), x0, max_step=model.ts, rtol=1e-8, atol=1e-6)
    r = np.array([ref(t) for t in sol.t])
    assert np.abs(sol.y[3] - r).max() < 3e-4            # m: on the reference
    p_ref = np.array([pr(t) for t in sol.t])
    # Pa: the rod pressure on its own, to 0.011 bar (held: 0.006; moving: 0.009, and
    # 0.014 without the rate's oil term, 2 bar without the moving reference at all)
    assert np.abs(sol.y[1] - p_ref).max() < 1.1e3


def test_a_reference_that_asks_too_much_flow_is_refused_or_shaped(params):
    fast = _ref_params(params, frequency_hz=1.0)
    ref = position_reference(fast, "sine")
    with pytest.raises(ConfigError, match=r"asks the piston bank for \d\.\d\d of its flow"):
        fit_reference(fast, ref)
    shaped, info = fit_reference(fast, ref, shape=True)
    assert 0.0 < info["time_scale"] < 1.0
    d = info["shaped_demand"]
    assert max(d["piston"], d["rod"]) <= 0.9 + 1e-6
    assert shaped(0.7 / info["time_scale"]) == pytest.approx(ref(0.7))
    # what the default references ask is within the banks
    for name in ("sine", "move", "step"):
        d = demand(params, position_reference(params, name))
        assert max(d["piston"], d["rod"]) < 1.0, name


def test_gain_files_of_version_1_still_load_as_the_papers_law(params):
    doc = design(params, tracking="paper")
    for k in ("tracking",):
        doc.pop(k)
    doc["version"] = 1
    doc["id"] = gain_set_id(doc)
    g = validate(doc, params.fingerprint(), params.ddm.sample_period_s)
    assert g.tracking == "paper" and g.feedforward is None


@pytest.mark.parametrize("edit,why", [
    (lambda d: d.pop("feedforward"), "needs its feedforward"),
    (lambda d: d["feedforward"].update(mass_kg=0.0), "mass_kg: must be positive"),
    (lambda d: d["feedforward"].update(lead_s=float("nan")), "lead_s: expected a finite"),
    (lambda d: d["feedforward"].update(extra=1.0), "feedforward.extra: unknown key"),
    (lambda d: d.update(tracking="fancy"), "tracking 'fancy' unknown"),
])
def test_a_bad_servo_gain_file_is_refused_with_the_reason(params, edit, why):
    doc = json.loads(json.dumps(design(params, tracking="servo")))
    edit(doc)
    doc["id"] = gain_set_id(doc)
    with pytest.raises(GainError, match=why):
        validate(doc, params.fingerprint(), params.ddm.sample_period_s)


def test_switching_paper_and_servo_mid_run_is_bumpless(params):
    """adopt() between two steps: the new law's fractions at that state equal the old
    law's, both ways, and the loop goes on tracking."""
    fp, ts = params.fingerprint(), params.ddm.sample_period_s
    gp = validate(design(params, tracking="paper"), fp, ts)
    gs = validate(design(params, tracking="servo"), fp, ts)
    from plant_emulator.model import Plant

    plant = Plant(params)
    ctl = make_controller(params, gs, None)
    bumps = []
    for k in range(1500):
        if k in (500, 1000):
            u_old, u_new = ctl.adopt(gp if k == 500 else gs)
            bumps.append(float(np.abs(u_new - u_old).max()))
        m = plant.measure()
        d = ctl.step(Sample(m.sample, m.pressure_piston_pa, m.pressure_rod_pa, m.position_m))
        plant.set_decision(0, d.chamber_piston, d.mode_piston)
        plant.set_decision(1, d.chamber_rod, d.mode_rod)
        plant.advance_samples(1)
    assert ctl.g.tracking == "servo" and len(bumps) == 2
    assert max(bumps) < 1e-9
    assert abs(plant.measure().position_m - ctl.ref(1500 * ts)) < 2e-3
