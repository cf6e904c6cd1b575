"""The rig's valves and its energy balance: pressure-driven openings, a limited
holding force, the motor -> pump transition, and a balance that closes term by term.
Each test compares against what the paper's literal valve model does, so a change that
undid the physics would fail."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ddhcd_rt.config.params import load_params
from plant_emulator import kernel as K
from plant_emulator.model import Plant
from plant_emulator.openloop import run_openloop, stroke_sequence_trace

MODES = [("pump", "idle"), ("motor", "idle"), ("idle", "pump"), ("idle", "motor"),
         ("pump", "motor"), ("motor", "pump"), ("idle", "idle")]


def _params(**valves):
    return load_params(overrides={"valves": valves} if valves else None)


@pytest.fixture(scope="module")
def physical():
    return _params()


@pytest.fixture(scope="module")
def paper():
    return _params(model="paper")


@pytest.mark.parametrize(("piston", "rod"), MODES)
def test_energy_balance_closes_in_every_openloop_mode(physical, piston, rod):
    """shaft + low-pressure supply = every loss + every change of stored energy, to 0.5 %
    of the shaft work (it closes to ~1e-5: the accounting is the scheme's own)."""
    t = run_openloop(physical, piston, rod, 0.5, 0.5).totals
    assert t["balance_residual"] <= 0.005, t
    for k in Plant.LOSS_TERMS:
        assert t[k] >= 0.0, k
    if piston != "idle":
        assert t["friction_loss_j"] > 0.0
    if "pump" in (piston, rod) and "motor" not in (piston, rod):
        # the supply fills the intake strokes: left out, the balance misses 1-2 % (the
        # old test's 3 % tolerance hid it)
        assert t["low_pressure_supply_j"] > 0.002 * t["shaft_energy_j"]
        resid_without = abs(t["balance_residual_j"] - t["low_pressure_supply_j"])
        assert resid_without / abs(t["shaft_energy_j"]) > 0.005


def test_the_pumping_and_motoring_efficiencies(physical, paper):
    """Targets of #15 (physical valves), and the paper's valves below them."""
    for params, ok in ((physical, True), (paper, False)):
        pump = run_openloop(params, "pump", "idle", 0.5, 1.0).totals
        motor = run_openloop(params, "motor", "idle", 0.5, 1.0).totals
        eta_p = pump["hydraulic_energy_j"] / pump["shaft_energy_j"]
        eta_m = motor["shaft_energy_j"] / motor["hydraulic_energy_j"]
        assert (eta_p >= 0.94 and eta_m >= 0.86) == ok, (params.valves.model, eta_p, eta_m)
        assert (max(pump["max_overshoot_bar"], motor["max_overshoot_bar"]) <= 30.0) == ok


def _overshoot(trace: np.ndarray) -> float:
    return float((trace[:, K.TR_P] - trace[:, K.TR_PMAN]).max()) / 1e5


def test_no_opening_or_transition_spikes_above_30_bar(physical, paper):
    """The default stroke sequence has every start and both direct transitions."""
    assert _overshoot(stroke_sequence_trace(physical)) <= 30.0
    assert _overshoot(stroke_sequence_trace(paper)) > 100.0


def _hpv_opening_ms(params) -> float:
    """Duration (ms) of the first passive HPV opening (0 -> full) of a pump stroke."""
    tr = stroke_sequence_trace(params, ("pump", "idle"))
    xh = tr[:, K.TR_XH]
    start = int(np.argmax(xh > 0.0))
    end = start + int(np.argmax(xh[start:] >= 1.0))
    return (tr[end, K.TR_T] - tr[start, K.TR_T]) * 1e3


def test_a_passive_opening_is_the_poppets_force_balance(physical, paper):
    """Far faster than the 3 ms of an active travel, and slower for a heavier poppet
    (about as sqrt(m): the force is the pressure across the seat)."""
    t_phys = _hpv_opening_ms(physical)
    t_heavy = _hpv_opening_ms(_params(hpv_moving_mass_kg=4 * physical.valves.hpv_moving_mass_kg))
    assert t_phys < 0.8
    assert _hpv_opening_ms(paper) == pytest.approx(physical.ddm.valve_time_s * 1e3, rel=0.02)
    assert 1.3 < t_heavy / t_phys < 2.5


def test_a_trapped_chamber_relieves_through_its_held_hpv(physical):
    """With the pumping HPV closed by Table 2's 353 deg the chamber is compressed sealed
    to TDC; the solenoid's 50 N give way at 25 bar instead of a 130 bar spike."""
    trapped = {"hpv_pump_closed_deg": physical.ddm.angle_hpv_pump_deg}
    hold = physical.valves.hpv_holding_pressure_pa / 1e5
    relieved = _overshoot(stroke_sequence_trace(_params(**trapped), ("pump", "idle")))
    sealed = _overshoot(stroke_sequence_trace(_params(**trapped, hpv_holding_force_n=1e6),
                                              ("pump", "idle")))
    assert hold <= relieved <= hold + 3.0
    assert sealed > 100.0


def test_motor_to_pump_keeps_the_hpv_open(physical, paper):
    """The motoring closure is reversed at the pump latch: the HPV never seats between the
    two strokes, and the chamber never over-expands (the paper's valves seat it, and the
    sealed expansion pulls the chamber to its vapour pressure)."""
    for params, reopened in ((physical, True), (paper, False)):
        tr = stroke_sequence_trace(params, ("motor", "pump"))
        ang = np.degrees(tr[:, K.TR_ANGLE])
        t = tr[:, K.TR_T]
        # the window from the motoring HPV closure (the first travel off full lift after
        # the motor stroke opened it) through BDC of the transition stroke
        opened = int(np.argmax(tr[:, K.TR_XH] >= 1.0))
        hm = (ang > 120.0) & (ang < 180.0) & (tr[:, K.TR_XH] < 1.0) & (t > t[opened])
        window = (t >= t[hm][0]) & (t <= t[hm][0] + 0.006)
        assert (tr[window, K.TR_XH].min() > 0.5) == reopened
        low = tr[window, K.TR_P].min()
        assert (low > params.ddm.low_pressure_pa - 1e5) == reopened


def test_the_paper_valves_reproduce_the_literal_model(paper):
    """model = "paper": one valve time, an unlimited hold and theta_HP at 353 deg."""
    P = Plant(paper).P
    assert P[K.P_POPPET] == 0.0 and math.isinf(P[K.P_DPHOLD])
    lead = paper.ddm.valve_lead_rad
    assert P[K.P_A_HP] == pytest.approx(
        (math.radians(paper.ddm.angle_hpv_pump_deg) - lead) % (2 * math.pi))


def test_a_closed_loop_run_balances_and_stays_below_the_spike_limit():
    """The servo loop on the default rig (3 s): the balance closes there too."""
    from ddhcd_rt.control.gains import default_gains_path, load
    from ddhcd_rt.ops.simulate import simulate

    params = load_params()
    gains = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
    res = simulate(params, gains, duration_s=3.0)
    m = res.metrics
    assert m["balance_residual"] <= 0.005, m
    assert m["max_overshoot_bar"] <= 32.0   # docs/model.md: grows with the line pressure
    assert m["valve_loss_j"] > 0 and m["accumulator_line_loss_j"] > 0
