"""The commissioning's scripted law and its guards, without a bus: the schedule is played
from the first sample the node runs, the plans are the schedule's own, a limit ends it in
idle, a resume after a hold ends it; the limits file and the steps list are checked."""

from __future__ import annotations

import math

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


def _attempts(params, outcomes, record):
    """A ``play`` for ``replayed``: each call writes its attempt's number to ``record``
    and returns a law that ran and ended as the next of ``outcomes`` says ("ok", "held":
    the node held and resumed, "limit": a pressure over the limit, "no rig")."""
    lim = Limits.default(params)
    calls = []

    def play():
        what = outcomes[len(calls)]
        calls.append(what)
        record.write_text(f"attempt {len(calls)}")
        law = ScriptedLaw(params, lambda i, k: (IDLE, IDLE), 50, lim)
        if what == "no rig":
            return law
        law.reset(_at_rest(100))
        law.step(_at_rest(100))
        if what == "held":
            law.reset(_at_rest(130))                 # the node resumed after a hold
        elif what == "limit":
            law.step(Sample(101, lim.pressure_max_pa + 1e5, 45e5, 0.1))
        return law

    return play, calls


def test_an_experiment_a_hold_voided_is_played_again_and_its_recording_kept(params,
                                                                           tmp_path):
    from ddhcd_rt.ops.commission.experiment import replayed

    rec = tmp_path / "sensors.blf"
    play, calls = _attempts(params, ["held", "held", "ok"], rec)
    law, voided = replayed(play, rec, retries=2)
    assert calls == ["held", "held", "ok"] and law.trip is None
    assert [v["recording"] for v in voided] == ["sensors.held-1.blf", "sensors.held-2.blf"]
    assert voided[0]["sample"] == 130 and "held" in voided[0]["why"]
    assert (tmp_path / "sensors.held-1.blf").read_text() == "attempt 1"   # nothing lost
    assert (tmp_path / "sensors.held-2.blf").read_text() == "attempt 2"
    assert rec.read_text() == "attempt 3"


@pytest.mark.parametrize("outcomes, plays, tripped", [
    (["limit"], 1, "pressure_piston"),          # a limit is the rig's: never played again
    (["held", "held", "held", "ok"], 3, "held"),   # retries spent: the hold stands
    (["no rig"], 1, None),
])
def test_a_limit_or_spent_retries_end_the_replays(params, tmp_path, outcomes, plays,
                                                  tripped):
    from ddhcd_rt.ops.commission.experiment import replayed
    from ddhcd_rt.ops.commission.run import _stopped

    rec = tmp_path / "sensors.blf"
    play, calls = _attempts(params, outcomes, rec)
    law, voided = replayed(play, rec, retries=2)
    assert len(calls) == plays and len(voided) == plays - 1
    if tripped is None:
        assert law.k0 is None
    else:
        assert tripped in law.trip[1]
        why = _stopped("sensors", {"trip": law.trip[1]})
        assert why is not None and tripped in why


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
    assert parse_steps("all") == ["listen", "conformance", "sensors", "excite", "verify"]
    assert parse_steps("sensors,listen") == ["listen", "sensors"]   # in their order
    with pytest.raises(UsageError, match="expected"):
        parse_steps("listen,dance")


# -- conformance: the checks' verdicts on made-up streams and echoes ------------------------
def _stream(tmp_path, params, n=300, skip_at=None, counter_slip_at=None, acc_every=5,
            swap_at=None, mid_sample=False):
    """A rig's stream as a .blf: SHAFT, PRESSURE, POSITION each sample (2 ms), ACCUMULATOR
    every ``acc_every``, RIG_STATUS and RIG_INFO every 100 ms; optionally a sample
    skipped, a PRESSURE E2E counter that slips, a sample whose POSITION comes before its
    PRESSURE (``swap_at``), or a recording that begins after the first sample's SHAFT and
    PRESSURE (``mid_sample``: a listener that starts while a sample is on the bus)."""
    import can

    from ddhcd_rt.wire import protocol as P

    c = P.Codec()
    ts = params.ddm.sample_period_s
    step = 360.0 * params.ddm.speed_rpm / 60.0 * ts
    path = tmp_path / "stream.blf"
    counters = {fid: 0 for fid in (P.SHAFT, P.PRESSURE, P.POSITION, P.ACCUMULATOR,
                                   P.RIG_STATUS)}

    def nxt(fid):
        counters[fid] += 1
        return counters[fid] - 1

    with can.Logger(str(path)) as log:
        k = 0
        for i in range(n):
            if skip_at is not None and i == skip_at:
                k += 1
            t = i * ts
            if counter_slip_at is not None and i == counter_slip_at:
                counters[P.PRESSURE] += 1
            frames = [c.shaft(k, math.radians(k * step), 157.0, nxt(P.SHAFT)),
                      c.pressure(k, 57e5, 45e5, nxt(P.PRESSURE)),
                      c.position(k, 0.1, nxt(P.POSITION))]
            if swap_at is not None and i == swap_at:
                frames[1], frames[2] = frames[2], frames[1]
            if mid_sample and i == 0:
                frames = frames[2:]
            for m in frames:
                m.timestamp = t
                log.on_message_received(m)
            if k % acc_every == 0:
                m = c.accumulator(k, 57e5, 45e5, nxt(P.ACCUMULATOR))
                m.timestamp = t
                log.on_message_received(m)
            if i % 50 == 0:
                for m in (c.encode(P.RIG_STATUS, {"State": 1, "MissingCommands": 0,
                                                  "LateCommands": 0, "BadCommands": 0},
                                   nxt(P.RIG_STATUS)),
                          c.encode(P.RIG_INFO, {"Mux": 0, "UptimeS": 1,
                                                "RejectedFrames": 0})):
                    m.timestamp = t
                    log.on_message_received(m)
            k += 1
    return path


def _failed(checks):
    return [c["check"] for c in checks if not c["pass"]]


def test_a_conforming_stream_passes_every_check(params, tmp_path):
    from ddhcd_rt.ops.commission.conformance import stream_checks

    checks = stream_checks(params, _stream(tmp_path, params))
    assert _failed(checks) == [] and len(checks) >= 10


def test_a_recording_that_begins_mid_sample_is_judged_from_its_first_shaft(params, tmp_path):
    """The listener may start while a sample's frames are on the bus: its first frames
    are then the rest of that sample, which says nothing of the rig's order."""
    from ddhcd_rt.ops.commission.conformance import stream_checks

    assert _failed(stream_checks(params, _stream(tmp_path, params, mid_sample=True))) == []


@pytest.mark.parametrize("kw, words", [
    ({"skip_at": 100}, "sample counter"),
    ({"counter_slip_at": 80}, "PRESSURE: E2E counter"),
    ({"acc_every": 10}, "ACCUMULATOR every 10 ms"),
    ({"swap_at": 120}, "SHAFT, PRESSURE, POSITION of that sample, in order"),
])
def test_a_stream_that_breaks_a_rule_fails_that_check(params, tmp_path, kw, words):
    from ddhcd_rt.ops.commission.conformance import stream_checks

    failed = _failed(stream_checks(params, _stream(tmp_path, params, **kw)))
    assert any(words in f for f in failed), failed


def _conforming_echo(params):
    """A conforming rig's echo of the latch experiment from sample 1000: the plans' ages
    through each withheld run, idle beyond their reach, fresh elsewhere."""
    from ddhcd_rt.ops.commission.conformance import latch_runs

    h = params.hil.plan_horizon
    runs = latch_runs(h)
    length = runs[-1][0] + runs[-1][1] + 60
    withheld = {i0 + j: j for i0, n in runs for j in range(n)}
    k0 = 1000
    echo = {k0 + i: (("planned", withheld[i] + 1) if withheld[i] + 1 < h else ("idled", 0))
            if i in withheld else ("fresh", 0) for i in range(length)}
    return h, runs, length, k0, echo


def test_the_latch_verdict_needs_the_plans_ages_then_idle(params):
    from ddhcd_rt.ops.commission.conformance import latch_verdict

    h, runs, length, k0, good = _conforming_echo(params)
    assert _failed(latch_verdict(good, k0, runs, h, length)) == []
    # a firmware that idles instead of applying a plan, and one that keeps a stale plan
    # beyond its reach
    idles = {k: (("idled", 0) if s[0] == "planned" else s) for k, s in good.items()}
    assert len(_failed(latch_verdict(idles, k0, runs, h, length))) == 4
    stale = dict(good)
    i0, n = runs[-1]
    stale[k0 + i0 + n - 1] = ("planned", h)
    failed = _failed(latch_verdict(stale, k0, runs, h, length))
    assert len(failed) == 1 and failed[0].startswith(f"{n} command(s) withheld")
    # the tool's own command before a run came late (the machine's): the rig was on a
    # plan already, and the run's ages go on from it; that is conforming
    late = dict(good)
    i0, n = runs[1]
    late[k0 + i0 - 1] = ("planned", 1)
    for j in range(n):
        late[k0 + i0 + j] = ("planned", 2 + j)
    assert _failed(latch_verdict(late, k0, runs, h, length)) == []


def test_a_late_command_that_reaches_the_rig_during_a_run_gives_the_newest_plan(params):
    """The tool's command before a run came late, after its own sample's cut but before
    a later one's: the rig keeps it for its plan (the latch rule), so from then on the
    newest plan is that command's, aged from its sample. Conforming (a slow day's
    commissioning saw it); going back to an older plan, or idling while the newest plan
    still covers the sample, is not."""
    from ddhcd_rt.ops.commission.conformance import latch_verdict

    h, runs, length, k0, good = _conforming_echo(params)
    i0, n = runs[2]                    # h - 1 withheld
    assert n >= 3
    k = k0 + i0
    on_time = dict(good)
    on_time[k - 1] = ("planned", 1)    # the command of k - 1 missed its own sample ...
    for j in range(n):                 # ... and reached the rig before the cut of k
        on_time[k + j] = ("planned", 1 + j)
    assert _failed(latch_verdict(on_time, k0, runs, h, length)) == []
    mid = dict(on_time)                # ... or only before the cut of k + 1
    mid[k] = ("planned", 2)
    assert _failed(latch_verdict(mid, k0, runs, h, length)) == []
    older = dict(on_time)              # back to the plan of k - 2: not the newest
    older[k + 1] = ("planned", 3)
    idles = dict(on_time)              # idle while the plan of k - 1 covers k + n - 1
    idles[k + n - 1] = ("idled", 0)
    for bad in (older, idles):
        failed = _failed(latch_verdict(bad, k0, runs, h, length))
        assert len(failed) == 1 and failed[0].startswith(f"{n} command(s) withheld")


def test_a_command_not_applied_fresh_must_be_counted_by_the_rig(params):
    from ddhcd_rt.ops.commission.conformance import latch_verdict

    h, runs, length, k0, echo = _conforming_echo(params)
    withheld = {i0 + j for i0, n in runs for j in range(n)}
    echo[k0 + 30] = ("planned", 1)      # a command the tool sent, not applied fresh
    t_of = {k0 + i: 0.002 * i for i in range(length + 2)}
    n_held = len(withheld)
    counted = [(0.0, 0, 0), (1.0, 1, n_held)]      # the rig counted it late
    assert _failed(latch_verdict(echo, k0, runs, h, length, t_of, counted)) == []
    uncounted = [(0.0, 0, 0), (1.0, 0, n_held)]    # ... or it did not
    assert _failed(latch_verdict(echo, k0, runs, h, length, t_of, uncounted)) == [
        "a command not applied fresh is counted late or missing"]


# -- the identification experiments' reference ----------------------------------------------
def test_the_excitation_is_smooth_visits_each_point_and_stays_asked_for(params):
    """The excitation's jet is its own derivatives (checked by central differences over
    the whole of it, across every segment's joints), it stands at each operating point
    between its multisine's fades, it ends standing where it began (the next step's
    reference starts there), its range and velocity are what it says, and the banks can
    give what it asks (the check ddhcd run makes)."""
    import numpy as np

    from ddhcd_rt.control.feedforward import fit_reference
    from ddhcd_rt.ops.commission.excitation import (
        MOVE_PEAK_M_S,
        RAMP_S,
        SETTLE_S,
        Excitation,
        excitation,
        operating_points,
    )

    ex = excitation(params, seconds=3.0)
    pts = operating_points(params)
    assert [s.x for s in ex.segments] == list(pts) and len(pts) == 3
    moves = [s.move_s for s in ex.segments] + [ex.return_s]
    assert ex.span_s == pytest.approx(sum(moves) + 4 * SETTLE_S + 3 * 3.0)
    h = 1e-5
    joints = [j for s in ex.segments for j in (s.t0, s.t0 + s.move_s, s.t_ms, s.t_ms + RAMP_S,
                                               s.t_end - RAMP_S, s.t_end)]
    joints += [ex.t_return + ex.return_s]
    # back where it began, standing, from the return's end on
    assert ex.segments[-1].x != ex.x_start
    for t in (ex.t_return + ex.return_s + 1e-6, ex.span_s, ex.span_s + 5.0):
        assert ex.jet(t) == pytest.approx((ex.x_start, 0.0, 0.0, 0.0), abs=1e-9)
    for t in np.linspace(0.0, ex.span_s, 2001):
        j0 = ex.jet(t)
        jm, jp = ex.jet(t - h), ex.jet(t + h)
        # r' = v and v' = a everywhere; a' = j but where the jerk steps (the quintic's
        # ends, as at the sine's fade-in)
        near = min(abs(t - j) for j in joints) < 2 * h
        for d in range(2 if near else 3):
            assert (jp[d] - jm[d]) / (2 * h) == pytest.approx(j0[d + 1], rel=1e-3,
                                                              abs=1e-5 * 10 ** d), (t, d)
    for s in ex.segments:   # standing at the point before the multisine, and after
        assert ex.jet(s.t_ms - 0.01) == pytest.approx((s.x, 0.0, 0.0, 0.0), abs=1e-12)
        assert ex.jet(s.t_end - 1e-9)[0] == pytest.approx(s.x, abs=1e-9)
        mid = np.array([ex.jet(t)[0] for t in np.linspace(s.t_ms + RAMP_S,
                                                         s.t_end - RAMP_S, 400)]) - s.x
        assert mid.std() > 0.5e-3 and np.abs(mid).max() <= 4e-3 + 1e-12
    ts = np.linspace(0.0, ex.span_s, 20001)
    xs = np.array([ex.jet(t)[0] for t in ts])
    vs = np.array([ex.jet(t)[1] for t in ts])
    assert ex.lo <= xs.min() and xs.max() <= ex.hi
    assert 0.5 * ex.velocity_peak_m_s < np.abs(vs).max() <= ex.velocity_peak_m_s + 1e-9
    # every move peaks at the moves' speed (the fit's viscous friction stands on them)
    assert np.abs(vs).max() == pytest.approx(MOVE_PEAK_M_S, rel=1e-3)
    fit_reference(params, ex)   # raises if a bank cannot deliver it
    # the rod pressure's reference: its rate is its derivative, held at the config's
    # value but for each point's multisine, within 6 bar of it
    p0 = params.control.rod_pressure_reference_pa
    for t in np.linspace(0.0, ex.span_s, 1001):
        pm, pp = ex.rod(t - h), ex.rod(t + h)
        assert (pp[0] - pm[0]) / (2 * h) == pytest.approx(ex.rod(t)[1], rel=1e-3, abs=1.0)
    for s in ex.segments:
        assert ex.rod(s.t_ms - 0.01) == (p0, 0.0) and ex.rod(s.t_end + 0.01) == (p0, 0.0)
        mid = np.array([ex.rod(t)[0] for t in np.linspace(s.t_ms + RAMP_S,
                                                         s.t_end - RAMP_S, 400)]) - p0
        assert mid.std() > 1e5 and np.abs(mid).max() <= 6e5 + 1e-6
    with pytest.raises(ValueError, match="fade in and out"):
        Excitation(0.1, (0.1,), 2 * RAMP_S)


def test_a_failed_conformance_says_what_the_rig_did():
    from ddhcd_rt.ops.commission.run import _stopped

    res = {"ok": False, "failed": ["5 command(s) withheld"], "checks": [
        {"check": "every frame decodes", "pass": True, "seen": "0 rejected"},
        {"check": "5 command(s) withheld", "pass": False,
         "seen": "planned 1, idled 0 (want planned 2, idled 0)"}]}
    why = _stopped("conformance", res)
    assert "5 command(s) withheld (seen: planned 1, idled 0 (want" in why
    assert "every frame decodes" not in why
