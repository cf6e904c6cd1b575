"""The commissioning's scripted law and its guards, without a bus: the schedule is played
from the first sample the node runs, the plans are the schedule's own, a limit ends it in
idle, a resume after a hold ends it; the limits file and the steps list are checked."""

from __future__ import annotations

import pytest

from ddhcd_rt.config.params import load_params
from ddhcd_rt.control.law import Sample
from ddhcd_rt.core.errors import ConfigError, UsageError
from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP, pump_slot
from ddhcd_rt.ops.commission.law import Limits, ScriptedLaw
from ddhcd_rt.ops.commission.run import parse_steps


@pytest.fixture(scope="module")
def params():
    return load_params()


def _warmed(params, schedule, length, limits=None):
    """The law as the node leaves it after its warm-up (a made-up start, steps, then a
    reset without a sample)."""
    law = ScriptedLaw(params, schedule, length, limits or Limits.default(params))
    law.reset(Sample(0, 45e5, 45e5, 0.1))
    for k in range(3):
        law.step(Sample(k, 45e5, 45e5, 0.1))
    law.plan(5)
    law.reset()
    return law


def _at_rest(k, p=57e5, x=0.1):
    return Sample(k, p, 45e5, x)


def test_the_schedule_plays_from_the_first_sample_and_plans_ahead(params):
    n = params.ddm.chambers_per_bank
    sched = lambda i, k: (PUMP, IDLE) if i % 3 == 0 else (IDLE, MOTOR)   # noqa: E731
    law = _warmed(params, sched, length=30)
    assert law.k0 is None                       # the warm-up left nothing behind
    law.reset(_at_rest(1000))                   # the node starts it at sample 1000
    d = law.step(_at_rest(1000))
    assert law.k0 == 1001 and (d.k, d.mode_piston, d.mode_rod) == (1001, PUMP, IDLE)
    assert d.chamber_piston == pump_slot(1001, n)
    assert law.plan(4) == [(IDLE, MOTOR), (IDLE, MOTOR), (PUMP, IDLE)]
    for k in range(1001, 1031):
        d = law.step(_at_rest(k))
    assert law.done and (d.mode_piston, d.mode_rod) == (IDLE, IDLE)   # past its end
    assert law.trip is None


def test_a_limit_ends_the_experiment_in_idle_and_says_which(params):
    lim = Limits.default(params)
    law = _warmed(params, lambda i, k: (PUMP, PUMP), length=1000, limits=lim)
    law.reset(_at_rest(0))
    assert law.step(_at_rest(0)).mode_piston == PUMP
    over = lim.pressure_max_pa + 1e5
    d = law.step(Sample(1, over, 45e5, 0.1))
    assert law.trip[0] == 1 and "pressure_piston" in law.trip[1]
    assert (d.mode_piston, d.mode_rod) == (IDLE, IDLE)
    assert law.plan(6) == [(IDLE, IDLE)] * 5          # the rig's plans idle too
    d = law.step(_at_rest(2))                          # back within: stays ended
    assert (d.mode_piston, d.mode_rod) == (IDLE, IDLE) and law.done


@pytest.mark.parametrize("sample, words", [
    (Sample(5, 57e5, 45e5, 0.0), "position"),
    (Sample(5, 57e5, float("nan"), 0.1), "pressure_rod not finite"),
])
def test_position_and_bad_values_trip(params, sample, words):
    law = _warmed(params, lambda i, k: (PUMP, IDLE), length=100)
    law.reset(_at_rest(4))
    law.step(_at_rest(4))
    law.step(sample)
    assert law.trip is not None and words in law.trip[1]


def test_velocity_is_checked_from_consecutive_positions(params):
    lim = Limits.default(params)
    law = _warmed(params, lambda i, k: (PUMP, IDLE), length=100, limits=lim)
    law.reset(_at_rest(0))
    law.step(_at_rest(0, x=0.1))
    step_m = 1.5 * lim.velocity_max_m_s * params.ddm.sample_period_s
    law.step(_at_rest(1, x=0.1 + step_m))
    assert law.trip is not None and "velocity" in law.trip[1]


def test_a_resume_after_a_hold_ends_the_experiment(params):
    law = _warmed(params, lambda i, k: (PUMP, IDLE), length=100)
    law.reset(_at_rest(10))
    law.step(_at_rest(10))
    law.reset(_at_rest(40))                      # the node resumes after a hold
    assert law.trip[0] == 40 and "held" in law.trip[1]
    assert law.step(_at_rest(40)).mode_piston == IDLE


def test_the_limits_file_is_checked(params, tmp_path):
    f = tmp_path / "limits.toml"
    f.write_text("[limits]\npressure_max_pa = 150e5\n")
    lim = Limits.load(f, params)
    assert lim.pressure_max_pa == 150e5
    assert lim.position_max_m == Limits.default(params).position_max_m
    for text, words in (("[limits]\nspeed = 1\n", "unknown key"),
                        ("[limits]\nvelocity_max_m_s = 'fast'\n", "finite number"),
                        ("[limits]\nposition_min_m = 0.3\nposition_max_m = 0.1\n", "want"),
                        ("[other]\n", "no [limits]"), ("[limits\n", "cannot read")):
        f.write_text(text)
        with pytest.raises(ConfigError, match=words.replace("[", r"\[")):
            Limits.load(f, params)


def test_the_steps_list(params):
    assert parse_steps("all") == ["listen", "sensors"]
    assert parse_steps("sensors,listen") == ["listen", "sensors"]   # in their order
    with pytest.raises(UsageError, match="expected"):
        parse_steps("listen,dance")
