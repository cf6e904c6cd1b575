"""The energy case: the valve-controlled drives on their own, and the saving computed
from the balances. Each drive's balance must close; the physics each supply stands for
must show (a blocked valve sends the whole pump flow over the relief, a load-sensing
pump follows the load)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ddhcd_rt.config.params import load_params
from ddhcd_rt.control.references import position_reference
from plant_emulator.valve_drive import PA, PB, PS, XV, ValveDrive


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def sine(params):
    return position_reference(params, "sine")


@pytest.mark.parametrize("supply", ["load_sensing", "constant_pressure"])
def test_each_valve_drive_balances_and_tracks(params, sine, supply):
    """pump = throttling + relief + friction + change of stored energy, to 0.5 % (it
    closes to the solver's tolerance), and the loop follows the sine."""
    kw = {} if supply == "load_sensing" else {"relief_pa": 90e5, "pump_flow_m3_s": 2.0e-4}
    run = ValveDrive(params, supply, 10.0, **kw).run(sine.jet, 3.0)
    e = run.energy
    assert e["balance_residual"] <= 0.005, e
    assert e["throttling_loss_j"] > 0 and e["friction_loss_j"] > 0
    assert (e["relief_loss_j"] > 0) == (supply == "constant_pressure")
    assert np.sqrt(np.mean(run.error ** 2)) < 1e-3


def test_a_blocked_valve_sends_the_whole_pump_flow_over_the_relief(params, sine):
    """Spool centred: no flow to the cylinder, which stands, and in steady state the
    pump's whole work is the relief's loss, at the relief setting."""
    relief, q = 80e5, 2.0e-4
    run = ValveDrive(params, "constant_pressure", 10.0, relief_pa=relief, pump_flow_m3_s=q,
                     spool=0.0).run(sine.jet, 1.0, window_s=(0.5, 1.0))
    e = run.energy
    assert e["throttling_loss_j"] == pytest.approx(0.0, abs=1e-9)
    assert abs(run.col(0)[-1] - run.col(0)[0]) < 1e-9          # the piston stands
    assert e["relief_loss_j"] == pytest.approx(e["pump_j"], rel=1e-3)
    p_s = run.col(PS)[-1]
    assert relief < p_s < relief + 2 * q / params.relief.conductance_m3_per_s_pa
    assert e["pump_j"] == pytest.approx(p_s * q * 0.5, rel=1e-3)


def test_the_load_sensing_pressure_follows_the_load(params, sine):
    """While the valve feeds a side, the supply sits the margin above that side's
    pressure, through the pump's first-order lag: the load pressure plus the margin,
    filtered with the pump's time constant, is the supply within a bar."""
    run = ValveDrive(params, "load_sensing", 10.0).run(sine.jet, 4.0)
    vd = params.valve_drive
    t, xv = run.t, run.col(XV)
    load = np.where(xv > 0, run.col(PA), np.where(xv < 0, run.col(PB), 0.0))
    target = np.empty_like(load)
    target[0] = run.col(PS)[0]
    a = (t[1] - t[0]) / vd.load_sensing_time_constant_s
    for k in range(1, t.size):
        target[k] = target[k - 1] + a * (load[k] + vd.load_sensing_margin_pa - target[k - 1])
    steady = (t > 1.0) & (np.abs(xv) > 0.05)
    assert steady.sum() > 500
    assert np.percentile(np.abs(run.col(PS) - target)[steady], 90) < 1e5
    gap = run.col(PS)[steady] - load[steady]
    assert np.median(gap) == pytest.approx(vd.load_sensing_margin_pa, rel=0.05)
    assert run.col(PB).min() >= params.ddm.cavitation_pressure_abs_pa - 1e5 - 1.0


def test_the_saving_is_what_the_balances_give():
    """One operating point, shortened: recompute every drive's input from its losses and
    storage by kind (their sum closes the balance), and the savings from those inputs."""
    from ddhcd_rt.ops.energy import KINDS, operating_point, saving

    p = operating_point(None, "nominal", 0.0, None, 2.0, kps=(10.0,))
    drives = p["drives"]
    for name, d in drives.items():
        assert d["balance_residual"] <= 0.005, name
        assert sum(d["kinds_j"][k] for k in KINDS) == pytest.approx(d["input_j"], rel=1e-9)
        assert abs(d["kinds_j"]["residual"]) <= 0.005 * abs(d["input_j"])
    e_dd = sum(drives["ddhcd"]["kinds_j"][k] for k in KINDS)
    for key, valve in (("saving_vs_load_sensing", "valve_load_sensing"),
                       ("saving_vs_constant_pressure", "valve_constant_pressure")):
        e_v = sum(drives[valve]["kinds_j"][k] for k in KINDS)
        assert p[key] == pytest.approx(1.0 - e_dd / e_v, rel=1e-9)
        assert p[key] == pytest.approx(saving(drives["ddhcd"]["input_j"],
                                              drives[valve]["input_j"]))
    # the constant-pressure drive throttles more and burns the rest over its relief
    cp, ls = drives["valve_constant_pressure"], drives["valve_load_sensing"]
    assert cp["input_j"] > ls["input_j"] and cp["kinds_j"]["relief"] > 0
    assert ls["kinds_j"]["relief"] == 0.0
    # the D-DHCD has no throttling valve: its losses are its own valves and lines
    assert drives["ddhcd"]["kinds_j"]["throttling"] == 0.0
    assert drives["ddhcd"]["kinds_j"]["ddm_valves"] > 0 and drives["ddhcd"]["kinds_j"]["lines"] > 0
    assert all(math.isfinite(d["rms_error_m"]) for d in drives.values())




def test_the_electric_drive_books_each_direction_of_the_shaft_power():
    """A shaft that takes 10 J, gives 6 J back and takes 2 J more: through a motor of
    90 % and a generator of 80 %, regenerating it draws 12/0.9 - 6*0.8 J; not
    regenerating (a brake resistor) 12/0.9 J; lossless and regenerating, the net 6 J."""
    from ddhcd_rt.ops.energy import electric_input

    e = np.array([0.0, 4.0, 10.0, 7.0, 4.0, 6.0])   # cumulative J at each sample
    el = electric_input(e, 0.9, 0.8)
    assert (el["shaft_in_j"], el["shaft_back_j"]) == pytest.approx((12.0, 6.0))
    assert el["regenerating"] == pytest.approx(12.0 / 0.9 - 6.0 * 0.8)
    assert el["not_regenerating"] == pytest.approx(12.0 / 0.9)
    assert electric_input(e, 1.0, 1.0)["regenerating"] == pytest.approx(6.0)
    # a pump that only ever takes power: both the same
    up = electric_input(np.cumsum(np.full(50, 3.0)), 0.9, 0.9)
    assert up["regenerating"] == up["not_regenerating"] == pytest.approx(49 * 3.0 / 0.9)


def test_the_ripple_is_the_velocity_about_the_references_and_bounds_the_tuning(params,
                                                                               sine):
    """The ripple of a motion that follows its reference with a 10 Hz wobble of 1 mm/s
    amplitude is 1/sqrt(2) mm/s; of the reference itself, nil. The valve drive's gain is
    the best-tracking one under the ripple bound: over the sine's first 3 s, 20 1/s
    tracks better than 10 1/s (0.084 against 0.092 mm) but ripples at 6.5 mm/s, over
    the bound, so 10 1/s is taken."""
    from ddhcd_rt.ops.energy import RIPPLE_BOUND_M_S, _tuned, ripple
    from plant_emulator.valve_drive import V

    t = np.linspace(0.0, 2.0, 4001)
    r = 0.1 + 0.02 * np.sin(2 * np.pi * 0.5 * t)
    v = np.gradient(r, t) + 1e-3 * np.sin(2 * np.pi * 10 * t)
    assert ripple(t, v, r, (0.0, 2.0)) == pytest.approx(1e-3 / np.sqrt(2), rel=0.01)
    assert ripple(t, np.gradient(r, t), r, (0.0, 2.0)) == pytest.approx(0.0, abs=1e-12)
    w = (0.0, 3.0)
    by_rms = {}
    for kp in (10.0, 20.0):
        one = _tuned(params, "load_sensing", sine.jet, 3.0, w, (kp,))
        by_rms[kp] = (float(np.sqrt(np.mean(one.error ** 2))),
                      ripple(one.t, one.col(V), one.reference, w))
    assert by_rms[20.0][0] < by_rms[10.0][0] and by_rms[20.0][1] > RIPPLE_BOUND_M_S
    run = _tuned(params, "load_sensing", sine.jet, 3.0, w, (10.0, 20.0))
    assert run.kp_per_s == 10.0
    assert ripple(run.t, run.col(V), run.reference, w) <= RIPPLE_BOUND_M_S
