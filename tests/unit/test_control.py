"""The control law: DLTI model, design, gain-file checks, modulator, closed loop."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are
from scipy.signal import cont2discrete

from ddhcd_rt.config.params import load_params
from ddhcd_rt.control.gains import GainError, gain_set_id, validate
from ddhcd_rt.control.law import DeltaSigma
from ddhcd_rt.control.model import (
    augment_integral,
    build_model,
    cylinder_continuous,
    fir_taps,
    utilisation,
    zoh,
)
from ddhcd_rt.design.lqr import DesignError, design, weights
from ddhcd_rt.ops.simulate import simulate


@pytest.fixture(scope="module")
def gains_doc(params):
    return design(params, "full")


@pytest.fixture(scope="module")
def gains(params, gains_doc):
    return validate(gains_doc, params.fingerprint(), params.ddm.sample_period_s)


# --- the DLTI model -------------------------------------------------------------------

@pytest.mark.parametrize("timing", ["rig", "paper"])
def test_fir_taps_sum_to_eta(params, timing):
    taps = fir_taps(params, timing)
    assert utilisation(params) == pytest.approx((1 - math.cos(math.radians(152.2))) / 2)
    assert taps.sum() == pytest.approx(utilisation(params), abs=1e-12)
    assert np.all(taps >= 0)


def test_state_counts(params):
    # the paper's model: instantaneous valves at theta_LM, no accumulators -> 26 / 6
    paper = build_model(params, "full", "paper", accumulators=False)
    assert paper.p == 9 and paper.n_states == 26
    assert build_model(params, "reduced", "paper", accumulators=False).n_states == 6
    # the rig: decisions a valve time earlier (2 more delay taps), plus 2 accumulators
    rig = build_model(params, "full", "rig", accumulators=True)
    assert rig.p == 11 and rig.n_states == 6 + 2 * 11 + 2 + 2 == 32
    assert build_model(params, "reduced", "rig", accumulators=True).n_states == 8


def test_model_follows_the_parameters(params):
    slow = load_params(overrides={"ddm": {"speed_rpm": 750.0}})
    m1, m2 = build_model(params), build_model(slow)
    assert m2.ts == pytest.approx(2 * m1.ts)
    # half the speed: half the valve lead in degrees, so the taps move (and shorten)
    t1, t2 = fir_taps(params), fir_taps(slow)
    assert t2.size == t1.size - 1 and not np.allclose(t1[1:], t2)
    assert t2.sum() == pytest.approx(t1.sum())
    big = load_params(overrides={"cylinder": {"mass_kg": 2632.0}})
    assert not np.allclose(build_model(big).Ap, m1.Ap)


def test_zoh_matches_expm_and_scipy(params):
    A, B = cylinder_continuous(params, 0.1, accumulators=True)
    Ad, Bd = zoh(A, B, 2e-3)
    n = A.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * 2e-3)
    assert np.allclose(Ad, E[:n, :n]) and np.allclose(Bd, E[:n, n:])
    Ad2, Bd2, *_ = cont2discrete((A, B, np.eye(n), np.zeros((n, 2))), 2e-3, method="zoh")
    assert np.allclose(Ad, Ad2, rtol=1e-9, atol=1e-12) and np.allclose(Bd, Bd2, rtol=1e-9)


def test_riccati_solution_satisfies_eq34(params, gains_doc):
    m = build_model(params, "full")
    As, Bs = augment_integral(m.At, m.Bt, m.Ct)
    Q, R = weights(params, m)
    S = solve_discrete_are(As, Bs, Q, R)
    resid = As.T @ S @ As - S + Q - (As.T @ S @ Bs) @ np.linalg.solve(
        Bs.T @ S @ Bs + R, Bs.T @ S @ As)
    assert np.abs(resid).max() < 1e-8 * max(1.0, np.abs(S).max())
    K = np.linalg.solve(Bs.T @ S @ Bs + R, Bs.T @ S @ As)  # Eq. 33
    assert np.allclose(K, np.array(gains_doc["gains"]["K_s"]), rtol=1e-6, atol=1e-9)
    assert gains_doc["spectral_radius"] < 1


def test_design_refuses_an_unstable_loop(params):
    # no weight on the integral states: LQR leaves them alone, |lambda| = 1 stays
    p = load_params(overrides={"control": {"q_integral_position": 0.0,
                                           "q_integral_pressure": 0.0}})
    with pytest.raises(DesignError, match="not stable"):
        design(p, "full")


# --- the gain file ----------------------------------------------------------------------

def _resign(doc):
    doc["id"] = gain_set_id(doc)
    return doc


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda d: d.pop("gains"), "missing key 'gains'"),
    (lambda d: d["gains"].pop("K_s"), "missing key 'gains.K_s'"),
    (lambda d: d.__setitem__("schema", "other"), "unknown schema"),
    (lambda d: d.__setitem__("version", 99), "unknown version"),
    (lambda d: d["gains"]["K_s"].pop(), "gains.K_s: wrong shape"),
    (lambda d: d["gains"]["L"][0].__setitem__(0, float("nan")), "gains.L: contains a non-finite"),
    (lambda d: d["gains"].__setitem__("K_s", (-np.array(d["gains"]["K_s"])).tolist()),
     "unstable"),
    (lambda d: d.__setitem__("fingerprint", "0" * 16), "is for other parameters"),
    (lambda d: d["design"].__setitem__("Ts", 4e-3), "does not match the sample period"),
    (lambda d: d["model"].__setitem__("plant_states", 5), "plant_states must be 4 or 6"),
])
def test_bad_gain_files_are_refused_with_the_reason(params, gains_doc, mutate, message):
    doc = copy.deepcopy(gains_doc)
    mutate(doc)
    if "id" in doc and "fingerprint" in doc:
        _resign(doc)  # reach the check under test, past the content id
    with pytest.raises(GainError, match=message.replace("(", r"\(").replace(")", r"\)")):
        validate(doc, params.fingerprint(), params.ddm.sample_period_s)


def test_edited_gain_file_fails_its_id(params, gains_doc):
    doc = copy.deepcopy(gains_doc)
    doc["gains"]["K_s"][0][0] *= 1.01
    with pytest.raises(GainError, match="id does not match"):
        validate(doc, params.fingerprint(), params.ddm.sample_period_s)


def test_gain_file_round_trips_through_json(params, gains_doc, tmp_path):
    from ddhcd_rt.control.gains import dump, load

    f = tmp_path / "g.json"
    dump(gains_doc, f)
    g = load(f, params.fingerprint(), params.ddm.sample_period_s)
    assert g.id == gains_doc["id"] and g.n_states == 32
    f.write_text("{not json")
    with pytest.raises(GainError, match="not valid JSON"):
        load(f, params.fingerprint(), params.ddm.sample_period_s)


# --- the modulator ----------------------------------------------------------------------

@pytest.mark.parametrize("u", [-1.0, -0.73, -0.5, -0.21, 0.0, 0.05, 1 / 3, 0.5, 0.87, 1.0])
def test_delta_sigma_averages_its_input(u):
    m = DeltaSigma()
    out = np.array([m.step(u) for _ in range(1000)])
    assert set(np.unique(out)) <= {-1, 0, 1}
    # over any window the sum of decisions is within 2 of the sum of inputs
    for n in (10, 37, 200, 1000):
        assert abs(out[-n:].sum() - u * n) <= 2.0
    assert abs(m.v) < 1.5


def test_delta_sigma_tracks_a_slow_input():
    m = DeltaSigma()
    k = np.arange(5000)
    u = 0.9 * np.sin(2 * np.pi * k / 2500)
    out = np.array([m.step(x) for x in u])
    # the decisions' running average follows u with an error bounded by the integrator
    err = np.cumsum(u[:-1]) - np.cumsum(out[1:])
    assert np.abs(err).max() < 1.5
    assert {-1, 1} <= set(np.unique(out))


# --- the closed loop on the non-linear plant ------------------------------------------------

def test_closed_loop_tracks_a_sine(params, gains):
    r = simulate(params, gains, "sine", duration_s=6.0)
    m = r.metrics
    assert m["max_position_error_m"] < 0.012      # 4 cm amplitude
    assert m["rms_position_error_after_transient_m"] < 0.006
    assert m["max_pressure_error_bar"] < 10.0     # the paper's +-10 bar
    assert m["estimator_velocity_rms_error_m_s"] < 0.01
    assert 0.0 < m["phase_lag_s"] < 0.5           # conservative tuning: a lag, not a mess
    assert m["shaft_energy_j"] > 0


def test_closed_loop_settles_a_step(params, gains):
    r = simulate(params, gains, "step", duration_s=4.0)
    e = r.col("position_m") - r.col("reference_m")
    t = r.col("t_s")
    assert np.abs(e[t > 3.0]).max() < 0.003  # settled within 3 mm 2.5 s after the step
    assert r.metrics["max_pressure_error_bar"] < 10.0


def test_reduced_design_also_closes_the_loop(params):
    g = validate(design(params, "reduced"), params.fingerprint(), params.ddm.sample_period_s)
    assert g.n_states == 8
    r = simulate(params, g, "sine", duration_s=4.0)
    assert r.metrics["max_position_error_m"] < 0.015


def test_full_state_feedback_runs(params, gains):
    r = simulate(params, gains, "sine", duration_s=3.0, full_state=True)
    assert r.metrics["max_position_error_m"] < 0.015


def test_cli_design_and_simulate(tmp_path, capsys):
    from ddhcd_rt.cli import main

    g = tmp_path / "g.json"
    assert main(["design", "-o", str(g), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["states"] == 32 and summary["stable"] is True
    assert main(["simulate", "--gains", str(g), "--duration", "1", "--out",
                 str(tmp_path / "sim"), "--json"]) == 0
    m = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert m["gains_id"] == summary["id"] and "rms_position_error_m" in m
    bad = tmp_path / "bad.json"
    doc = json.loads(g.read_text())
    doc["fingerprint"] = "f" * 16
    doc["id"] = gain_set_id(doc)
    bad.write_text(json.dumps(doc))
    assert main(["simulate", "--gains", str(bad), "--duration", "0.1"]) == 3
    assert "is for other parameters" in capsys.readouterr().err


def test_phase_lag_measures_a_known_delay():
    from ddhcd_rt.ops.simulate import phase_lag_s

    t = np.arange(0, 7.3, 2e-3)
    r = 0.1 + 0.04 * np.sin(2 * np.pi * 0.2 * t)
    y = 0.1 + 0.035 * np.sin(2 * np.pi * 0.2 * (t - 0.173)) + 1e-4 * np.cos(40 * t)
    assert phase_lag_s(t, r, y, 0.2) == pytest.approx(0.173, abs=2e-3)


def test_shipped_gains_fit_the_defaults(params, gains):
    from ddhcd_rt.design.lqr import design

    g = gains
    fresh = design(params, "full")
    assert g.n_states == fresh["model"]["states"]
    assert np.allclose(g.K_s, np.array(fresh["gains"]["K_s"]), rtol=1e-6, atol=1e-9)
