"""The non-linear drive model: each test asserts physics that a wrong model would break."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_emulator import kernel as K
from plant_emulator.model import IDLE, MOTOR, PUMP, Plant, beta_table
from plant_emulator.openloop import run_openloop, stroke_sequence_trace

DEG = math.pi / 180


def _events(trace: np.ndarray, col: int) -> list[tuple[float, float]]:
    """(time, local angle deg) of each start of an opening of the valve in ``col``."""
    x = trace[:, col]
    idx = np.nonzero((x[1:] > 0.0) & (x[:-1] == 0.0))[0] + 1
    return [(trace[i, K.TR_T], math.degrees(trace[i, K.TR_ANGLE])) for i in idx]


@pytest.fixture(scope="module")
def seq(params):
    return stroke_sequence_trace(params, ("pump", "idle", "motor", "idle"))


def test_passive_openings_at_expected_angles(seq, params):
    d = params.ddm
    hpv = _events(seq, K.TR_XH)
    lpv = _events(seq, K.TR_XL)
    assert len(hpv) == 2, hpv  # one pump stroke, one motor stroke
    pump_open, motor_open = hpv[0][1], hpv[1][1]
    # pumping: LPV closed by theta_LP, the HPV opens once the compression reaches p_H
    assert d.angle_lpv_pump_deg < pump_open < d.angle_lpv_pump_deg + 40
    # motoring: LPV closed by theta_LM; the precompression (already begun by the throttling
    # of the closing LPV) opens the HPV in the last 10 deg of the LPV travel or by TDC
    assert motor_open > d.angle_lpv_motor_deg - 10 or motor_open < 10
    # after each stroke the LPV reopens passively: after TDC (pump), before BDC (motor)
    reopen = [a for (t, a) in lpv]
    assert any(0 < a < 45 for a in reopen), reopen
    # (motoring: the throttling of the closing HPV may crack the LPV in its last 10 deg)
    assert any(d.angle_hpv_motor_deg - 10 < a < 180 for a in reopen), reopen


def test_pressure_within_bounds_apart_from_spikes(seq, params):
    p = seq[:, K.TR_P]
    pm = seq[:, K.TR_PMAN]
    lo, hi = params.ddm.low_pressure_pa - 1.5e5, pm + 5e5
    inside = (p >= lo) & (p <= hi)
    assert inside.mean() > 0.95  # spikes at the valve transitions are short
    assert p.min() >= params.ddm.cavitation_pressure_abs_pa - params.oil.atmospheric_pressure_pa


def test_idle_moves_no_oil_to_high_side(params):
    pl = Plant(params)
    n = 2 * pl.n  # two revolutions, everything idle
    tr = np.zeros((n * pl.steps_per_sample, K.N_TR))
    pl.advance_steps(tr.shape[0], trace=tr)
    assert np.all(tr[:, K.TR_XH] == 0.0)
    assert abs(pl.totals()["volume_piston_bank_m3"]) < 1e-3 * params.ddm.displacement_piston_bank_m3


def _steady_flow(params, piston, rod, frac):
    pl = Plant(params)
    run_openloop(params, piston, rod, frac, 0.1, plant=pl)
    t0 = pl.totals()
    run_openloop(params, piston, rod, frac, 0.2, plant=pl)
    t1 = pl.totals()
    return {k: (t1[k] - t0[k]) / 0.2 for k in t1}


def test_bank_delivery_scales_with_fraction(params):
    d = params.ddm
    f = d.speed_rpm / 60
    eta = (1 - math.cos(d.angle_hpv_motor_deg * DEG)) / 2
    full = d.displacement_piston_bank_m3 * d.chambers_per_bank * f
    q1 = _steady_flow(params, "pump", "idle", 1.0)
    q_half = _steady_flow(params, "pump", "idle", 0.5)
    q0 = _steady_flow(params, "idle", "idle", 1.0)
    assert q1["volume_piston_bank_m3"] == pytest.approx(eta * full, rel=0.05)
    assert q_half["volume_piston_bank_m3"] == pytest.approx(0.5 * q1["volume_piston_bank_m3"],
                                                            rel=0.03)
    assert abs(q0["volume_piston_bank_m3"]) < 1e-3 * full
    # idling costs little shaft power: under 3 % of pumping
    assert abs(q0["shaft_energy_j"]) < 0.03 * q1["shaft_energy_j"]
    # the rod bank motors: oil out of the rod side, energy back to the shaft
    qm = _steady_flow(params, "idle", "motor", 1.0)
    rod_full = d.displacement_rod_bank_m3 * d.chambers_per_bank * f
    assert -qm["volume_rod_bank_m3"] == pytest.approx(eta * rod_full, rel=0.10)
    assert qm["shaft_energy_j"] < 0


def test_energy_balance_at_the_ddm_ports(params):
    """The machine alone: shaft work + what the low-pressure supply gives = hydraulic work
    delivered + valve losses + compression work held in the chambers' oil (0.1 %; the
    whole rig's balance is tests/unit/test_valves.py)."""
    pl = Plant(params)
    run_openloop(params, "pump", "motor", 0.7, 0.3, plant=pl)
    t = pl.totals()
    assert t["valve_loss_j"] > 0
    assert t["shaft_energy_j"] + t["low_pressure_supply_j"] == pytest.approx(
        t["hydraulic_energy_j"] + t["valve_loss_j"] + t["oil_chambers_j"], rel=1e-3)


def test_mass_balance(params):
    """Oil from the banks = cylinder volume change + accumulator oil + compressed volume."""
    pl = Plant(params)
    tab, u0, du = beta_table(params, params.cylinder.bulk_modulus_max_pa)
    patm = params.oil.atmospheric_pressure_pa
    c = params.cylinder

    def inv_beta(p):
        return np.interp(np.sqrt(p + patm), u0 + du * np.arange(tab.size), tab)

    x0, pp0, vo0 = pl.mech[K.X], pl.mech[K.PP], pl.mech[K.VOP]
    comp = 0.0
    spread = 0
    for _k in range(150):
        spread = (spread + 7) % 10
        up = PUMP if spread < 6 else IDLE
        pl.apply_sample_decisions(pl.sample + 1, up, IDLE)
        p_before = pl.mech[K.PP]
        v_before = c.dead_volume_piston_m3 + c.area_piston_m2 * pl.mech[K.X]
        pl.advance_samples(1)
        p_after = pl.mech[K.PP]
        v_after = c.dead_volume_piston_m3 + c.area_piston_m2 * pl.mech[K.X]
        comp += 0.5 * (v_before * inv_beta(p_before) + v_after * inv_beta(p_after)) * (
            p_after - p_before)
    delivered = pl.totals()["volume_piston_bank_m3"]
    cyl = c.area_piston_m2 * (pl.mech[K.X] - x0)
    acc = pl.mech[K.VOP] - vo0
    assert pl.mech[K.PP] != pp0
    assert delivered > 0
    assert cyl + acc + comp == pytest.approx(delivered, rel=0.01)


def test_step_halving_changes_stroke_volume_little(params):
    vols = []
    for step in (2e-5, 1e-5):
        pl = Plant(params, step_s=step)
        run_openloop(params, "pump", "motor", 1.0, 0.1, plant=pl)
        t = pl.totals()
        vols.append((t["volume_piston_bank_m3"], t["volume_rod_bank_m3"], t["pump_strokes"]))
    (a_p, a_r, a_n), (b_p, b_r, b_n) = vols
    assert a_n == b_n  # same strokes
    assert abs(a_p - b_p) / abs(b_p) < 0.005
    assert abs(a_r - b_r) / abs(b_r) < 0.005


def test_end_stop_is_soft_and_holds(params):
    pl = Plant(params)
    res = run_openloop(params, "pump", "motor", 1.0, 3.0, plant=pl)
    x = res.samples[:, 1]
    stroke = params.cylinder.stroke_m
    assert x.max() > stroke - 1e-3  # it did reach the stop
    assert x.max() < stroke + 2e-3  # penetration of a stiff contact, not a wall breach
    assert np.all(np.isfinite(res.samples))
    assert abs(res.samples[-1, 2]) < 0.01  # at rest against the stop


def test_relief_valve_bounds_pressure_against_the_stop():
    from ddhcd_rt.config.params import load_params

    # small accumulators so that the pressure builds up within a second against the stop
    p = load_params(overrides={"accumulator": {"volume_piston_m3": 1e-4, "volume_rod_m3": 1e-4},
                               "simulation": {"initial_position_m": 0.19}})
    pl = Plant(p)
    res = run_openloop(p, "pump", "motor", 1.0, 1.0, plant=pl)
    assert res.samples[:, 1].max() < p.cylinder.stroke_m + 2e-3
    assert pl.totals()["relief_volume_m3"] > 0
    assert res.samples[:, 3].max() < p.relief.pressure_pa + 15e5


def test_load_holds_with_all_idle(params):
    # from force equilibrium, all idle: nothing moves
    pl = Plant(params)
    x0 = pl.mech[K.X]
    run_openloop(params, "idle", "idle", 1.0, 3.0, plant=pl)
    assert abs(pl.mech[K.X] - x0) < 1e-6
    # after a motion, all idle: no oil passes the closed HPVs (the valves do not leak) and,
    # with the Karnopp friction (the default rig), the piston stands where it stopped
    run_openloop(params, "pump", "motor", 0.6, 0.2, plant=pl)
    run_openloop(params, "idle", "idle", 1.0, 0.5, plant=pl)
    before = pl.totals()
    x1 = pl.mech[K.X]
    run_openloop(params, "idle", "idle", 1.0, 2.0, plant=pl)
    after = pl.totals()
    vd = params.ddm.displacement_piston_bank_m3
    assert abs(after["volume_piston_bank_m3"] - before["volume_piston_bank_m3"]) < 1e-3 * vd
    assert abs(after["volume_rod_bank_m3"] - before["volume_rod_bank_m3"]) < 1e-3 * vd
    assert params.simulation.friction_law == "karnopp"
    assert pl.mech[K.V] == 0.0 and abs(pl.mech[K.X] - x1) < 1e-9   # it stands


def test_decision_latched_only_at_its_slot(params):
    """A motor decision for a chamber that is not at its slot waits for that chamber's
    decision angle; a chamber with no decision idles."""
    pl = Plant(params)
    k = pl.sample + 1
    other = pl.motor_slot(k + 3)  # reaches phi_m three samples later
    pl.set_decision(0, other, MOTOR)
    pl.advance_samples(k + 2)
    assert pl.totals()["motor_strokes"] == 0
    pl.advance_samples(2)
    assert pl.totals()["motor_strokes"] == 1
    # the decision was consumed: one revolution later nothing more happens
    pl.advance_samples(pl.n)
    assert pl.totals()["motor_strokes"] == 1


def test_kernel_orifice_equals_the_physics_laws():
    from ddhcd_rt.core import physics

    for g, dp in ((2e-7, 0.0), (2e-7, 3e3), (2e-7, -4e5), (5e-7, 1e6)):
        q, dq = K._orifice(g, dp, 0.05e5 ** 2)
        assert q == pytest.approx(physics.orifice_flow(g, dp, 0.05e5 ** 2), rel=1e-12)
        assert dq == pytest.approx(physics.orifice_dflow(g, dp, 0.05e5 ** 2), rel=1e-12)


def test_karnopp_sticks_below_break_away_and_slides_above_it():
    """physics.karnopp_step: at rest under less than F_s the piston stays exactly at rest
    (friction = the applied force); above it, it breaks away against F_s; sliding, the
    slip law of Eq. 2; a step that would carry the velocity through zero stops it."""
    from ddhcd_rt.core.physics import karnopp_step, slip_friction

    m, dt, bc, fc, fs, vs = 1316.0, 2e-5, 6480.0, 1740.8, 1790.8, 0.007
    assert karnopp_step(0.0, 1500.0, m, dt, bc, fc, fs, vs) == (0.0, 1500.0)
    assert karnopp_step(0.0, -1790.0, m, dt, bc, fc, fs, vs) == (0.0, -1790.0)
    v, f = karnopp_step(0.0, 2000.0, m, dt, bc, fc, fs, vs)
    assert f == fs and v == pytest.approx(dt * (2000.0 - fs) / m)
    v, f = karnopp_step(0.01, 500.0, m, dt, bc, fc, fs, vs)
    assert f == pytest.approx(slip_friction(0.01, bc, fc, fs, vs))
    assert v == pytest.approx(0.01 + dt * (500.0 - f) / m)
    # 10 um/s, pushed back: the slip law would reverse it within the step -> it stops
    assert karnopp_step(1e-5, 0.0, m, dt, bc, fc, fs, vs) == (0.0, m * 1e-5 / dt)


@pytest.mark.parametrize("law,creeps", [("tanh", True), ("karnopp", False)])
def test_a_pumped_load_stands_with_every_chamber_idle_only_with_stiction(law, creeps):
    """A 0.3 s pump pulse, then 3 s with every chamber idle. The tanh
    law gives way under the force left over (0.1-1 mm/s of creep); with the Karnopp law
    the piston stands (creep <= 1e-6 m/s), and no stroke starts in either."""
    from ddhcd_rt.config.params import load_params

    p = load_params(overrides={"simulation": {"friction_law": law}})
    res = run_openloop(p, "pump", "idle", 0.5, 0.3, hold_s=3.0)
    s = res.summary()
    assert s["hold_strokes"] == 0
    if creeps:
        assert s["creep_m_s"] > 1e-5
    else:
        assert s["creep_m_s"] <= 1e-6 and abs(s["final_velocity_m_s"]) < 0.2


@pytest.mark.parametrize("piston, fraction, want", [
    ("pump", 1.0, {"pump"}), ("motor", 1.0, {"motor"}), ("idle", 1.0, {"idle"}),
    ("pump", 0.0, {"idle"}),
])
def test_the_run_says_what_it_told_chamber_1_and_keeps_the_hold(params, piston, fraction,
                                                                want):
    """``chamber_sequence``: the piston bank's chamber 1, a revolution each, as the run's
    mode and fraction decided it (the open-loop plot traces it); ``hold_samples``: the
    hold's samples after the run's, in time order, the piston standing."""
    res = run_openloop(params, piston, "idle", fraction, 0.4, hold_s=0.2)
    assert len(res.chamber_sequence) == 8 and set(res.chamber_sequence) == want
    h = res.hold_samples
    assert h.shape == (round(0.2 / params.ddm.sample_period_s), 5)
    assert h[0, 0] > res.samples[-1, 0] and np.all(np.diff(h[:, 0]) > 0)
    assert h[-1, 1] == pytest.approx(res.samples[-1, 1] + res.hold["hold_travel_m"],
                                     abs=1e-12)
    assert run_openloop(params, piston, "idle", fraction, 0.1).hold_samples is None


def test_half_the_decisions_of_a_bank_reach_chamber_1_every_revolution_or_never(params):
    """An even spread of 0.5 over 20 chambers gives a chamber the same decision every
    revolution (it comes at the same phase of the spread): all strokes or none."""
    seq = run_openloop(params, "pump", "idle", 0.5, 0.4).chamber_sequence
    assert len(set(seq)) == 1 and len(seq) == 8


def test_a_load_force_is_carried_by_the_piston_side():
    """cylinder.load_force_n: the rig starts in equilibrium with it (the piston side
    higher by F/A_p), stands with every chamber idle, and the balance books its work."""
    from ddhcd_rt.config.params import load_params

    base = Plant(load_params())
    heavy = Plant(load_params(overrides={"cylinder": {"load_force_n": 10e3}}))
    a_p = heavy.params.cylinder.area_piston_m2
    assert heavy.mech[K.PP] - base.mech[K.PP] == pytest.approx(10e3 / a_p, rel=1e-9)
    x0 = heavy.mech[K.X]
    heavy.advance_samples(250)
    assert heavy.mech[K.X] == pytest.approx(x0, abs=1e-9)
    run_openloop(heavy.params, "motor", "idle", 0.5, 0.8, plant=heavy)
    t = heavy.totals()
    assert heavy.mech[K.X] < x0 - 1e-3                      # lowered against the load
    assert t["load_j"] == pytest.approx(10e3 * (heavy.mech[K.X] - x0), rel=1e-9)
    assert t["balance_residual"] < 0.005
