"""The elemental laws: limits and signs that a wrong formula would break."""

from __future__ import annotations

import numpy as np
import pytest

from ddhcd_rt.core import physics as ph


def beta(params, p_gauge, beta_f=None):
    o = params.oil
    return ph.bulk_modulus(np.asarray(p_gauge) + o.atmospheric_pressure_pa,
                           beta_f or params.ddm.bulk_modulus_max_pa, o.air_fraction,
                           o.air_reference_pressure_pa, o.air_polytropic_exponent)


def test_bulk_modulus_limits(params):
    bf = params.ddm.bulk_modulus_max_pa
    # high pressure: the air is dissolved/compressed away, pure oil remains
    assert beta(params, 400e5) == pytest.approx(bf, rel=0.05)
    # monotonic rise over the working range
    p = np.linspace(0, 300e5, 200)
    assert np.all(np.diff(beta(params, p)) > 0)
    # at low pressure the free air dominates: oil and gas act as springs in series, so
    # beta ~ kappa p / (air share of the volume); at 1 Pa the air is nearly all of it
    eps = params.oil.air_fraction
    for pabs in (2e3, 2e4):
        air = eps * (1e5 / pabs) ** (1 / 1.4)
        share = air / (air + (1 - eps))
        b = ph.bulk_modulus(pabs, bf, eps, 1e5, 1.4)
        assert b == pytest.approx(1.4 * pabs / share, rel=0.02)
    assert ph.bulk_modulus(1.0, bf, eps, 1e5, 1.4) == pytest.approx(1.4, rel=0.05)
    # at 25 bar (the paper's linearisation point) well below beta_max
    assert 0.3 * bf < beta(params, 25e5) < 0.9 * bf


def test_no_air_means_constant_modulus():
    for p in (1e4, 1e5, 50e5, 300e5):
        assert ph.bulk_modulus(p, 1.6e9, 0.0, 1e5, 1.4) == pytest.approx(1.6e9, rel=1e-12)


def test_orifice_regularisation():
    g, lam2 = 1 / 5e6, (0.05e5) ** 2
    # square-root law far from zero
    assert ph.orifice_flow(g, 4e5, lam2) == pytest.approx(g * np.sqrt(4e5), rel=1e-4)
    assert ph.orifice_flow(g, -4e5, lam2) == pytest.approx(-g * np.sqrt(4e5), rel=1e-4)
    # finite slope at zero, and the analytic derivative matches a finite difference
    for dp in (0.0, 1e3, 5e3, 1e5):
        h = 1.0
        fd = (ph.orifice_flow(g, dp + h, lam2) - ph.orifice_flow(g, dp - h, lam2)) / (2 * h)
        assert ph.orifice_dflow(g, dp, lam2) == pytest.approx(fd, rel=1e-5)


def test_friction_opposes_motion_and_has_stribeck_peak(params):
    c = params.cylinder
    f = lambda v: ph.friction_force(v, c.viscous_friction_ns_per_m, c.coulomb_friction_n,  # noqa: E731
                                    c.stribeck_friction_n, c.stribeck_velocity_m_per_s,
                                    c.friction_slope_s_per_m)
    assert f(0.0) == 0.0
    assert f(0.05) > 0 and f(-0.05) == pytest.approx(-f(0.05))
    # the static part tends to F_s at small speed and to F_c at high speed (corrected Eq. 2)
    static = lambda v: f(v) - c.viscous_friction_ns_per_m * v  # noqa: E731
    expect = (c.coulomb_friction_n + (c.stribeck_friction_n - c.coulomb_friction_n)
              * np.exp(-0.002 / c.stribeck_velocity_m_per_s)) * np.tanh(
        c.friction_slope_s_per_m * 0.002)
    assert static(0.002) == pytest.approx(expect, rel=1e-9)
    assert static(0.2) == pytest.approx(c.coulomb_friction_n, rel=1e-6)


def test_accumulator_empty_below_precharge_and_adiabatic_above():
    assert ph.accumulator_pressure(0.0, 3e-3, 40e5, 1.4, 1e5) == pytest.approx(40e5)
    assert ph.accumulator_pressure(-1e-4, 3e-3, 40e5, 1.4, 1e5) == pytest.approx(40e5)
    p = ph.accumulator_pressure(1e-3, 3e-3, 40e5, 1.4, 1e5)
    assert p + 1e5 == pytest.approx(41e5 * 1.5 ** 1.4)


def test_end_stop_pushes_only():
    assert ph.end_stop_force(0.1, 1.0, 0.2, 1e8, 1e5) == 0.0
    assert ph.end_stop_force(-1e-3, -0.1, 0.2, 1e8, 1e5) > 0
    # moving away from the stop faster than the spring pushes: no pull
    assert ph.end_stop_force(-1e-6, 10.0, 0.2, 1e8, 1e5) == 0.0
    assert ph.end_stop_force(0.201, 0.1, 0.2, 1e8, 1e5) < 0


def test_poppet_constant_acceleration_profile():
    s = np.linspace(0, 1, 101)
    x = ph.poppet_position(s)
    assert x[0] == 0 and x[-1] == 1 and x[50] == pytest.approx(0.5)
    v = np.gradient(x, s)
    assert v[0] == pytest.approx(0, abs=0.05) and v[-1] == pytest.approx(0, abs=0.05)
    a = np.gradient(v, s)
    assert np.allclose(a[5:45], 4.0, atol=1e-6) and np.allclose(a[56:95], -4.0, atol=1e-6)


def test_the_bulk_modulus_table_of_the_docs_is_what_the_model_gives(capsys):
    """docs/model.md gives beta at six gauge pressures; ``plant-emulator beta`` computes
    them from the parameters: the page and the model agree."""
    import json
    import re
    from pathlib import Path

    from plant_emulator.cli import main

    assert main(["beta", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    page = (Path(__file__).resolve().parents[2] / "docs" / "model.md").read_text()
    m = re.search(r"the\s+chambers\s+have\s+([\d/\s]+),\s+the\s+cylinder\s+side\s+([\d/\s]+)",
                  page)
    assert m, "the table's sentence moved"

    def row(text):
        return [int(v) for v in text.split("/")]
    assert got["chambers_bar"] == row(m.group(1))
    assert got["cylinder_side_bar"] == row(m.group(2))
