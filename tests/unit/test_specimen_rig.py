"""A rig that is not its model: chamber faults in the kernel, the sensors, a specimen."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ddhcd_rt.config.params import ConfigError, load_params
from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP
from plant_emulator import kernel as K
from plant_emulator.model import ChamberFault, Plant, pump_slot
from plant_emulator.sensors import Sensors
from plant_emulator.specimen import BANDS, CHAMBER_BANDS, RigSetup, Specimen


@pytest.fixture(scope="module")
def params():
    return load_params()


def _one_stroke(params, mode: int, fault: str | None = None, bank: int = 0,
                trace: bool = False):
    """One stroke of the chamber at the pump slot of sample 40 (a pump, or a motor
    stroke of the motor slot), its bank's delivered volume (m^3) over 16 samples, and
    the chamber's trace."""
    pl = Plant(params)
    pl.advance_samples(40)
    k0 = pl.sample
    ch = pump_slot(k0, pl.n) if mode == PUMP else pl.motor_slot(k0)
    if fault:
        pl.add_fault(ChamberFault.parse(fault.format(bank=("piston", "rod")[bank], i=ch)))
    pl.apply_sample_decisions(k0, mode if bank == 0 else IDLE, mode if bank == 1 else IDLE)
    v0 = pl.acc[K.A_VOL_P + bank]
    n = 16 * pl.steps_per_sample
    tr = np.zeros((n, K.N_TR)) if trace else None
    pl.advance_steps(n, trace=tr, trace_bank=bank, trace_chamber=ch)
    return pl.acc[K.A_VOL_P + bank] - v0, tr


@pytest.mark.parametrize("mode", [PUMP, MOTOR])
def test_a_stuck_open_lpv_delivers_no_volume(params, mode):
    healthy, _ = _one_stroke(params, mode)
    dead, _ = _one_stroke(params, mode, "{bank}:{i}:lpv-stuck-open")
    vd = params.ddm.displacement_piston_bank_m3
    assert abs(healthy) > 0.8 * vd                 # a stroke moves most of V_d
    assert abs(dead) < 0.02 * vd                    # the stuck chamber moves nothing


def test_a_stuck_closed_hpv_delivers_nothing_and_is_relieved(params):
    dead, tr = _one_stroke(params, PUMP, "{bank}:{i}:hpv-stuck-closed", trace=True)
    assert abs(dead) < 0.02 * params.ddm.displacement_piston_bank_m3
    # the chamber pressurised against its shut HPV: relieved near the bound, not beyond
    assert tr[:, K.TR_P].max() < K.CHAMBER_RELIEF_PA + 20e5
    assert tr[:, K.TR_XH].max() == 0.0


def test_a_slow_valve_closes_later(params):
    _, fast = _one_stroke(params, PUMP, trace=True)
    _, slow = _one_stroke(params, PUMP, "{bank}:{i}:slow", trace=True)

    def closed_at(tr):   # the first time the LPV is shut
        return tr[np.argmax(tr[:, K.TR_XL] <= 0.0), K.TR_T]

    dt = closed_at(slow) - closed_at(fast)
    ts = params.ddm.valve_time_s
    # three times the travel time: it ends about 2 t_s later (it starts at the same angle)
    assert dt == pytest.approx(2 * ts, rel=0.15)


def test_a_leaking_chamber_delivers_less(params):
    healthy, _ = _one_stroke(params, PUMP)
    leaky, _ = _one_stroke(params, PUMP, "{bank}:{i}:leaking=5e-12")
    assert 0.2 * healthy < healthy - leaky < 0.8 * healthy


def test_a_fault_starts_at_its_time(params):
    pl = Plant(params)
    pl.add_fault(ChamberFault.parse("rod:7:slow=2@0.1"))
    pl.advance_samples(49)
    assert pl.chp[1, 7, K.CH_TSL] == params.ddm.valve_time_s and not pl.faults_started
    pl.advance_samples(2)
    assert pl.chp[1, 7, K.CH_TSL] == pytest.approx(2 * params.ddm.valve_time_s)
    assert pl.faults_started == [(50, 1, 7, "slow")]


@pytest.mark.parametrize("text", ["piston:3", "shaft:1:slow", "rod:x:slow", "rod:1:stuck",
                                  "rod:1:slow=0.5", "rod:1:leaking=-1", "rod:-1:slow",
                                  "rod:1:slow@nan"])
def test_a_bad_chamber_fault_is_refused_with_its_reason(text):
    with pytest.raises(ValueError, match="chamber fault"):
        ChamberFault.parse(text)


def test_a_seed_gives_the_same_specimen_and_another_seed_another(params):
    a, b, c = (Specimen.draw(params, s) for s in (7, 7, 8))
    assert a.as_dict(params) == {**b.as_dict(params)}
    assert a.overrides != c.overrides
    # every parameter of the bands is set, and within its band
    for (sec, key), (kind, lo, hi) in BANDS.items():
        base, v = getattr(getattr(params, sec), key), a.overrides[sec][key]
        if kind == "scale":
            assert lo * base <= v <= hi * base
        elif kind == "offset":
            assert base + lo <= v <= base + hi
        else:
            assert lo <= v <= hi
    for key in CHAMBER_BANDS:
        assert a.chambers[key].shape == (2, params.ddm.chambers_per_bank)
    rig = a.rig_params(params)
    assert rig.accumulator.precharge_piston_pa == a.overrides["accumulator"][
        "precharge_piston_pa"]
    assert rig.fingerprint() != params.fingerprint()


def test_a_specimen_file_sets_exactly_what_it_says(params, tmp_path):
    n = params.ddm.chambers_per_bank
    f = tmp_path / "rig.toml"
    f.write_text("[cylinder]\ncoulomb_friction_n = 2000.0\n[chambers]\n"
                 f"displacement_m3 = {{piston = {[1.2e-6] * n}, rod = {[0.8e-6] * n}}}\n")
    s = Specimen.choose(str(f), params)
    assert s.rig_params(params).cylinder.coulomb_friction_n == 2000.0
    pl = RigSetup(s).plant(params)
    assert (pl.chp[0, :, K.CH_VD] == 1.2e-6).all() and (pl.chp[1, :, K.CH_VD] == 0.8e-6).all()
    d = s.as_dict(params)
    assert d["cylinder"] == {"coulomb_friction_n": 2000.0}
    assert d["chambers"]["displacement_m3"]["rod"] == [0.8e-6] * n


@pytest.mark.parametrize("body, why", [
    ("[cylinder]\nno_such_key = 1.0\n", "no_such_key"),
    ("[chambers]\ndisplacement_m3 = {piston = [1.0]}\n", "piston"),
    ("[chambers]\nshape = {piston = [1.0], rod = [1.0]}\n", "unknown key"),
    ("[cylinder\n", "cannot read"),
])
def test_a_bad_specimen_file_is_refused_naming_what(params, tmp_path, body, why):
    f = tmp_path / "bad.toml"
    f.write_text(body)
    with pytest.raises(ConfigError, match=why):
        Specimen.choose(str(f), params)


def test_the_sensors_add_their_noise_offset_and_steps(params):
    rig = load_params(overrides={"sensors": {"pressure_offset_rod_pa": 1e5,
                                             "position_offset_m": 1e-4}})
    pl = Plant(rig)
    sens, ideal = Sensors(rig, seed=3), Sensors.none(rig)
    m = pl.measure()
    assert ideal.read(m) is m
    reads = [sens.read(m) for _ in range(2000)]
    s = rig.sensors
    dp = np.array([r.pressure_rod_pa - m.pressure_rod_pa for r in reads])
    assert dp.mean() == pytest.approx(1e5, abs=3 * s.pressure_noise_pa / math.sqrt(2000))
    assert dp.std() == pytest.approx(s.pressure_noise_pa, rel=0.1)
    x = np.array([r.position_m for r in reads])
    assert np.allclose(x / s.position_resolution_m, np.round(x / s.position_resolution_m))
    assert (x - m.position_m).mean() == pytest.approx(1e-4, abs=1e-6)
    # the same seed repeats; the encoder reads whole counts
    again = [Sensors(rig, seed=3).read(m) for _ in range(1)]
    assert again[0] == reads[0]
    q = 2 * math.pi / s.encoder_counts_per_rev
    assert reads[0].shaft_angle_rad / q == pytest.approx(round(reads[0].shaft_angle_rad / q))


def test_advancing_no_step_still_calls_the_kernel(params, monkeypatch):
    """The rig's warm-up (``advance_samples(0)``) loads the compiled kernel before its
    clock starts: a first real sample that compiled it was half a second late."""
    calls = []
    real = K.advance

    def spy(*a):
        calls.append(a[-5])   # n_steps
        return real(*a)

    pl = Plant(params)
    monkeypatch.setattr(K, "advance", spy)
    pl.advance_samples(0)
    assert calls == [0]
