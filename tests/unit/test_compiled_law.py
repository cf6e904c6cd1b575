"""The compiled law (``control/_lawcore.c``) against the pure-Python law it stands in for:
the same decisions, fractions and state over random states and gain sets, the same plans;
and a module that cannot be used leaves the pure-Python law running, named."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from ddhcd_rt.control import law as L
from ddhcd_rt.control.gains import validate
from ddhcd_rt.control.law import Controller, Sample
from ddhcd_rt.core.errors import ConfigError
from ddhcd_rt.runtime.service import make_controller

pytestmark = pytest.mark.skipif(L._LAWCORE is None, reason=L.LAWCORE_WHY)

#: how close to a quantiser threshold a modulator may sit before rounding (the products'
#: sums in another order) may decide it either way
NEAR = 1e-9


@pytest.fixture(scope="module")
def gain_sets(params, gains):
    """The shipped servo form (full), the paper's law, and the reduced design."""
    from ddhcd_rt.design.lqr import design

    fp, ts = params.fingerprint(), params.ddm.sample_period_s
    return {"servo": gains,
            "paper": validate(design(params, tracking="paper"), fp, ts),
            "reduced": validate(design(params, "reduced"), fp, ts)}


def _pair(params, g, scale_k=1.0, scale_l=1.0):
    if scale_k != 1.0 or scale_l != 1.0:   # another gain set of the same layout
        g = dataclasses.replace(g, K_s=g.K_s * scale_k, L=g.L * scale_l)
    ref = make_controller(params, g, None).ref
    mk = lambda law: Controller(g, params.ddm.chambers_per_bank, ref,  # noqa: E731
                                params.control.rod_pressure_reference_pa,
                                params.ddm.sample_period_s, law=law)
    return mk("python"), mk("compiled")


def _near_threshold(ctl: Controller) -> bool:
    v = ctl.v
    return any(abs(abs(x) - 0.5) < NEAR for x in v)


def _same_state(a: Controller, b: Controller) -> None:
    np.testing.assert_allclose(b.w, a.w, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(b.xp, a.xp, rtol=1e-9, atol=1e-9)
    assert (a.k, a.hist0, a.saturated, a.skipped) == (b.k, b.hist0, b.saturated, b.skipped)
    assert a.r == b.r


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(form=st.sampled_from(["servo", "paper", "reduced"]),
       scale_k=st.floats(0.5, 2.0), scale_l=st.floats(0.5, 1.5),
       k0=st.integers(0, 3000),
       state=st.lists(st.floats(-2.0, 2.0), min_size=64, max_size=64),
       scale=st.sampled_from([1.0, 0.1, 0.01]),
       meas=st.tuples(st.floats(0.0, 300e5), st.floats(0.0, 300e5), st.floats(0.0, 0.4)),
       isolate=st.one_of(st.none(), st.tuples(st.integers(0, 1), st.integers(0, 19))))
def test_the_compiled_law_decides_as_the_python_law(params, gain_sets, form, scale_k,
                                                    scale_l, k0, state, scale, meas,
                                                    isolate):
    """From a random state (estimate, histories, modulators, integral states) of a gain
    set scaled at random, with a chamber isolated or not: one step and the plan after it
    give the same decisions and, to rounding, the same fractions and state. The state is
    scaled down at times, so that the fractions do not saturate and the integral action
    runs."""
    a, b = _pair(params, gain_sets[form], scale_k, scale_l)
    start = Sample(k0, 120e5, 40e5, 0.2)
    for c in (a, b):
        c.reset(start)
        c.step(start)
        w = c.w
        n = len(w)
        w[:] = np.array(state[:n]) * scale
        for i in (c._iub, c._iub + 1):      # decisions are modes
            w[i] = round(w[i] / 2.0)
        for h in (c._ihp, c._ihr):
            w[h] = np.round(w[h] / 2.0)
        if isolate is not None:
            c.isolate(*isolate)
    s = Sample(k0 + 1, *meas)
    da, db = a.step(s), b.step(s)
    assume(not _near_threshold(a))
    assert da[:5] == db[:5]
    assert db.u_piston == pytest.approx(da.u_piston, rel=1e-9, abs=1e-9)
    assert db.u_rod == pytest.approx(da.u_rod, rel=1e-9, abs=1e-9)
    _same_state(a, b)
    # the plan: the same steps on the predicted measurements, the state left as it was
    before = b.w.copy()
    pa, pb = a.plan(8), b.plan(8)
    assert np.array_equal(b.w, before)
    # a plan entry may differ only after a step that sat on a threshold: compare up to it
    assert len(pa) == len(pb) == 7
    assert pa == pb


def test_a_long_run_decides_every_sample_alike(params, gain_sets):
    """Closed on itself (each measurement the prediction, a disturbance added): 5000
    samples of step, plan and prefetch, every decision and plan the same."""
    a, b = _pair(params, gain_sets["servo"])
    rng = np.random.default_rng(7)
    s = Sample(0, 120e5, 40e5, 0.2)
    for k in range(5000):
        noise = rng.normal(size=3) * (2e4, 2e4, 2e-5)
        da, db = a.step(s), b.step(s)
        assert da[:5] == db[:5], k
        assert a.plan(6) == b.plan(6), k
        a.prefetch(k + 6)
        b.prefetch(k + 6)
        p = a.predicted_sample()
        s = Sample(k + 1, p.pressure_piston_pa + noise[0], p.pressure_rod_pa + noise[1],
                   p.position_m + noise[2])
    _same_state(a, b)
    assert (a.law, b.law) == ("python", "compiled")


def test_a_non_finite_value_is_refused_alike(params, gain_sets):
    a, b = _pair(params, gain_sets["servo"])
    s = Sample(3, 120e5, 40e5, 0.2)
    for c in (a, b):
        c.step(s)
        d = c.step(Sample(4, float("nan"), 40e5, 0.2))
        assert d.fault == "non_finite" and (d.mode_piston, d.mode_rod) == (0, 0)
        assert c.faults == 1


def test_a_row_not_computed_ahead_is_computed_when_asked(params, gain_sets):
    """The ring of per-sample values the compiled law reads: a step or a plan far from
    the last prefetch (a gap in the samples) fills what it needs, with the same result."""
    a, b = _pair(params, gain_sets["servo"])
    for c in (a, b):
        c.step(Sample(10, 120e5, 40e5, 0.2))
    for c in (a, b):
        c.prefetch(16)
    s = Sample(5000, 121e5, 41e5, 0.21)
    assert a.step(s)[:5] == b.step(s)[:5]
    assert a.plan(8) == b.plan(8)


def test_the_sparse_core_takes_a_new_matrix_and_refuses_a_plan_past_its_limit(
        params, gain_sets):
    """The compiled object keeps M's nonzeros (built at ``__init__``): initialised again
    with another gain set's matrix it decides as a controller of that set, and a plan
    longer than the ring (or 64 samples) is refused, not cut short."""
    a, b = _pair(params, gain_sets["servo"])
    _, other = _pair(params, gain_sets["paper"])
    s = Sample(0, 120e5, 40e5, 0.2)
    for c in (a, b, other):
        c.step(s)
        c.prefetch(12)
    twin = other._cc
    args = (np.ascontiguousarray(b._M), b._kt, b._kv, b._n_p, b._io, b._iy, b._iv, b._ixi,
            b._iub, b._nm[0], b._nm[1], b._nm[3], b.ff is not None)
    twin.__init__(*args)     # other's object now computes b's law on b's ring
    m0, m1 = b.limit
    assert twin.plan(b.w, b.k, 7, m0, m1) == b.plan(8) == a.plan(8)
    with pytest.raises(ValueError, match="at most 64"):
        b._cc.plan(b.w, b.k, 65, m0, m1)


def test_a_tracked_hold_keeps_the_integrators_and_resumes_without_a_bump(
        params, gain_sets):
    """``track``: each law (Python and compiled, alike) steps its estimate on the held
    samples (and on a given-up one's prediction), keeps its integral states and its
    modulators (v takes in u = 0; only the decision made before the hold leaves it),
    decides idle; ``resume`` goes on from there, its first fractions zero, and the step
    after that is the law again (the bias decays in RESUME_BUMP_SAMPLES)."""
    a, b = _pair(params, gain_sets["servo"])
    rng = np.random.default_rng(3)
    ms = [Sample(k, 46.8e5 + 2e5 * np.sin(k / 40), 30e5 + rng.normal(0, 2e4),
                 0.1 + 0.01 * np.sin(k / 60)) for k in range(200)]
    for c in (a, b):
        for s in ms[:120]:
            c.step(s)
            c.plan(6)
            c.prefetch(s.k + 6)
    ixi, iv = a._ixi, a._iv
    xi0, v0 = a.w[ixi:ixi + 2].copy(), a.w[iv:iv + 2] - np.array(a.ub, float)
    for c in (a, b):
        assert c.track()                      # sample 120 given up: its prediction
        for s in ms[121:126]:
            assert c.track(s)
    _same_state(a, b)
    assert a.k == 125 and a.ub == (0, 0) and a.u == [0.0, 0.0]
    np.testing.assert_array_equal(a.w[ixi:ixi + 2], xi0)
    np.testing.assert_allclose(a.w[iv:iv + 2], v0, atol=1e-12)
    assert not a.resume(ms[127])              # not the sample after the last tracked
    for c in (a, b):
        assert c.resume(ms[126])
        d = c.step(ms[126])
        assert (d.u_piston, d.u_rod) == pytest.approx((0.0, 0.0), abs=1e-12)
    # the resume's step went on from the kept integral states (a reset zeroes them): xi0
    # and the step's own integral action on the tracking errors it measured
    nm = a._nm
    step_xi = [a.r / nm[3] - a.xp[3], a.rod_reference_pa(126) / nm[1] - a.xp[1]]
    np.testing.assert_allclose(a.w[ixi:ixi + 2], xi0 + step_xi, atol=1e-12)
    for s in ms[127:140]:
        assert a.step(s)[:5] == b.step(s)[:5]
        assert a.plan(6) == b.plan(6)
    # the paper's law resumes by a reset (its integral states carry the operating point)
    p, _ = _pair(params, gain_sets["paper"])
    p.step(ms[0])
    assert p.track(ms[1]) and not p.resume(ms[2])


# -- a module that cannot be used ------------------------------------------------------
def test_a_corrupt_compiled_module_leaves_the_python_law_named(tmp_path, monkeypatch):
    pkg = tmp_path / "fakelaw"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    ext = __import__("importlib.machinery").machinery.EXTENSION_SUFFIXES[0]
    (pkg / f"_lawcore{ext}").write_bytes(b"\x7fELF this is not a shared object")
    monkeypatch.syspath_prepend(str(tmp_path))
    mod, why = L.load_compiled("fakelaw._lawcore")
    assert mod is None and why.startswith("no compiled law (ImportError")


def test_a_compiled_module_of_another_interface_is_not_used(tmp_path, monkeypatch):
    pkg = tmp_path / "otherlaw"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    # the build before this interface (a checkout pulled and not installed again)
    old = L.LAWCORE_ABI - 1
    (pkg / "_lawcore.py").write_text(f"ABI = {old}\nclass Core: pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    mod, why = L.load_compiled("otherlaw._lawcore")
    assert mod is None and f"interface {old}, not {L.LAWCORE_ABI}" in why
    sys.modules.pop("otherlaw._lawcore", None)


def test_the_law_is_chosen_and_says_which(params, gains, monkeypatch):
    ref = make_controller(params, gains, None).ref
    args = (gains, params.ddm.chambers_per_bank, ref,
            params.control.rod_pressure_reference_pa, params.ddm.sample_period_s)
    assert Controller(*args).law == "compiled"
    py = Controller(*args, law="python")
    assert py.law == "python" and "asked for" in py.law_why
    with pytest.raises(ConfigError, match="one of auto, compiled, python"):
        Controller(*args, law="fast")
    monkeypatch.setattr(L, "_LAWCORE", None)
    monkeypatch.setattr(L, "LAWCORE_WHY", "no compiled law (ImportError: gone)")
    fallback = Controller(*args)
    assert fallback.law == "python" and "ImportError: gone" in fallback.law_why
    with pytest.raises(ConfigError, match="ImportError: gone"):
        Controller(*args, law="compiled")


def test_a_copy_runs_its_own_compiled_law(params, gain_sets):
    """A deep copy (the plan tests' twin, a pickled controller) builds its own compiled
    object on its own ring: the two step alike and apart."""
    import copy

    _, b = _pair(params, gain_sets["servo"])
    b.step(Sample(0, 120e5, 40e5, 0.2))
    twin = copy.deepcopy(b)
    assert twin.law == "compiled" and twin._cc is not b._cc and twin._kt is not b._kt
    s = Sample(1, 121e5, 41e5, 0.21)
    assert twin.step(s) == b.step(s)
    np.testing.assert_array_equal(twin.w, b.w)
    twin.step(Sample(2, 150e5, 41e5, 0.21))
    assert twin.k == 2 and b.k == 1
