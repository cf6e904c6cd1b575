"""The servo form's targets, measured as ``ddhcd simulate --json`` measures them:
the default sine, estimated state, the non-linear plant, 10 s."""

from __future__ import annotations

import pytest

from ddhcd_rt.control.gains import validate
from ddhcd_rt.ops.simulate import simulate

pytest.importorskip("control")
from ddhcd_rt.design.lqr import design  # noqa: E402

pytestmark = pytest.mark.offline  # runs no node in real time


def test_the_servo_form_tracks_ten_times_better_than_the_papers_law(params):
    """The servo form's targets on the default sine (estimated state, non-linear plant)."""
    fp, ts = params.fingerprint(), params.ddm.sample_period_s
    paper = simulate(params, validate(design(params, tracking="paper"), fp, ts), None, 10.0)
    servo = simulate(params, validate(design(params, tracking="servo"), fp, ts), None, 10.0)
    ms, mp = servo.metrics, paper.metrics
    assert ms["rms_position_error_m"] <= 0.4e-3
    assert ms["rms_position_error_m"] * 10 <= mp["rms_position_error_m"]
    assert ms["max_position_error_m"] <= 1.5e-3
    assert ms["max_pressure_error_bar"] <= 10.0
    assert ms["saturated_fraction"] <= 0.10
    assert ms["velocity_ripple_rms_m_s"] <= mp["velocity_ripple_rms_m_s"] * 1.05
