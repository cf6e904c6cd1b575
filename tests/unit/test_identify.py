"""``ddhcd identify`` without a fit: the replay of an experiment is the rig's own run
(the echo applied at its sample, the shaft's angles), a commissioning's recording reads
back as it was written, every kind of bad input is refused with what is missing (exit
2, nothing written), and RIG.toml is a config the product loads."""

from __future__ import annotations

import json

import numpy as np
import pytest
from identify_data import offline_excite, write_commissioning

from ddhcd_rt.cli import main
from ddhcd_rt.config.params import load_params
from ddhcd_rt.core.errors import IdentifyError, UsageError
from ddhcd_rt.ops.identify import replay as R
from ddhcd_rt.ops.identify.experiments import Experiment, load_experiments
from ddhcd_rt.ops.identify.rigfile import rig_document, sensor_figures, write_rig


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def ideal(params):
    """A short excite played offline, true signals, at the fit's step (the replay's)."""
    return offline_excite(params, params, seconds=1.2, sensors=False, step_s=R.FIT_STEP_S,
                          k0=37)


def test_the_replay_of_the_true_parameters_is_the_rig_s_run(params, ideal):
    """Replayed with the parameters it was made with, the experiment comes out as it was
    (the echo applied at its own sample and slot, the angle of a run that began 37
    samples into a revolution): every sample within the anchors' smoothing, and far
    from a replay whose echo is shifted by one sample."""
    assert ideal.modes.any(axis=1).mean() > 0.3   # it strokes
    an = R.Anchors(ideal, params.ddm.sample_period_s, params.ddm.chambers_per_bank)
    pred = R.replay(params, ideal, an)
    s = pred.scored
    assert s.sum() == ideal.n - an.first - 1
    e_p = np.abs(pred.p_piston - ideal.p_piston)[s]
    e_x = np.abs(pred.x - ideal.x)[s]
    assert e_p.max() < 0.3e5 and np.sqrt(np.mean(e_p ** 2)) < 0.05e5
    # (the anchors' velocity from a quadratic through 21 samples of a rippling position)
    assert np.sqrt(np.mean(e_x ** 2)) < 30e-6 and e_x.max() < 100e-6
    shifted = Experiment("shifted", ideal.k0, ideal.x, ideal.p_piston, ideal.p_rod,
                         np.vstack([[0, 0], ideal.modes[:-1]]).astype(np.int8), ideal.acc,
                         ideal.shaft_rpm)
    late = R.replay(params, shifted, an)
    assert np.sqrt(np.mean((late.p_piston - ideal.p_piston)[s] ** 2)) > 4 * np.sqrt(
        np.mean(e_p ** 2))


def test_a_commissioning_reads_back_as_written(params, ideal, tmp_path):
    d = write_commissioning(tmp_path / "c", params, ideal)
    got = load_experiments(d, params)["excite"]
    assert got.k0 == ideal.k0 and got.n == ideal.n
    np.testing.assert_array_equal(got.modes, ideal.modes)
    assert np.abs(got.x - ideal.x).max() <= 2.5e-6 + 1e-12  # the DBC's 5 um
    assert np.abs(got.p_piston - ideal.p_piston).max() <= 0.01e5 / 2 + 1
    np.testing.assert_array_equal(got.acc[:, 0], ideal.acc[:, 0])
    assert got.shaft_rpm == pytest.approx(params.ddm.speed_rpm, rel=1e-3)


def _refused(d, params, match):
    with pytest.raises(IdentifyError, match=match):
        load_experiments(d, params)


def test_each_bad_input_is_refused_with_what_is_missing(params, ideal, tmp_path):
    _refused(tmp_path / "nowhere", params, "no such directory")
    (tmp_path / "empty").mkdir()
    _refused(tmp_path / "empty", params, "not a commissioning's directory")
    d = write_commissioning(tmp_path / "other", params, ideal, fingerprint="0123456789abcdef")
    _refused(d, params, "recorded against another config .* the --config the "
                        "commissioning ran with")
    d = write_commissioning(tmp_path / "nothing", params, ideal)
    (d / "excite.blf").unlink()
    _refused(d, params, "nothing to fit: no excite step")
    d = write_commissioning(tmp_path / "limit", params, ideal,
                            trip="velocity 101.0 mm/s beyond 100 mm/s")
    _refused(d, params, "stopped at a limit \\(velocity 101.0 mm/s")
    d = write_commissioning(tmp_path / "cut", params, ideal)
    blob = (d / "excite.blf").read_bytes()
    (d / "excite.blf").write_bytes(blob[: len(blob) // 2])
    _refused(d, params, "truncated: the recording ends at sample")
    d = write_commissioning(tmp_path / "rpm", params, ideal, speed_rpm=1800.0)
    _refused(d, params, "a recording of another rig: its shaft at 1800 rpm")
    # a verify that stopped at a limit is left out, said, and the fit stands on excite
    d = write_commissioning(tmp_path / "verify", params, ideal, verify=ideal)
    (d / "verify.json").write_text(json.dumps({"first_sample": ideal.k0 + 1,
                                               "samples": ideal.n - 2,
                                               "trip": "velocity -112.5 mm/s"}))
    skipped = {}
    assert list(load_experiments(d, params, skipped)) == ["excite"]
    assert skipped == {"verify": "stopped at a limit (velocity -112.5 mm/s)"}
    d = write_commissioning(tmp_path / "junk", params, ideal)
    (d / "excite.blf").write_bytes(b"not a log at all" * 10)
    _refused(d, params, "cannot read the recording|damaged|no complete rig sample")


def test_the_command_says_it_in_one_line_exits_2_and_writes_nothing(params, ideal,
                                                                    tmp_path, capsys):
    d = write_commissioning(tmp_path / "limit", params, ideal, trip="position 180 mm")
    out = tmp_path / "rig.toml"
    assert main(["identify", str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stopped at a limit (position 180 mm)" in err[0]
    assert not out.exists()
    out.write_text("# the user's\n")   # an existing file is never overwritten
    with pytest.raises(SystemExit) as exc:
        main(["identify", str(d), "--out", str(out)])
    assert exc.value.code == 2 and out.read_text() == "# the user's\n"


def test_the_rig_file_is_a_config_with_the_fit_and_the_sensors(params, tmp_path):
    fitted = load_params(overrides={"cylinder": {"coulomb_friction_n": 1500.0},
                                    "accumulator": {"volume_rod_m3": 3.1e-3}})
    rows = [{"name": "cylinder.coulomb_friction_n", "ci95": 20.0, "determined": True},
            {"name": "accumulator.volume_rod_m3", "ci95": 1e-4, "determined": False,
             "would_determine": "x", "note": "the data leave it at its prior"}]
    extra = {"sensors": sensor_figures({"pressure_noise_bar": {"piston": 0.2, "rod": 0.3},
                                        "position_noise_um": 2.5})}
    text = rig_document(fitted, rows, extra, ["a header"])
    got = write_rig(tmp_path / "rig.toml", text)
    assert got.cylinder.coulomb_friction_n == 1500.0
    assert got.accumulator.volume_rod_m3 == 3.1e-3
    assert got.sensors.pressure_noise_pa == pytest.approx(0.25e5)
    assert got.sensors.position_noise_m == pytest.approx(2.5e-6)
    assert got.cylinder.mass_kg == params.cylinder.mass_kg
    assert "NOT determined by the data: the data leave it at its prior" in text
    with pytest.raises(UsageError, match="never overwritten"):
        write_rig(tmp_path / "rig.toml", text)
    # a text that is no config is not written
    with pytest.raises(Exception, match="coulomb"):
        write_rig(tmp_path / "bad.toml", text.replace("1500.0", "-1.0"))
    assert not (tmp_path / "bad.toml").exists()
    assert json.dumps(extra)  # plain numbers


def test_without_verify_the_excite_s_last_third_is_held_out(params, ideal):
    """Without a verify step, the fit has excite's first two thirds and validation its
    last, replayed from excite's start (its accumulators and chambers from the model's
    own run) and scored on the last third alone."""
    from ddhcd_rt.ops.identify.fit import predict
    from ddhcd_rt.ops.identify.run import split

    fit_on, held, cut = split({"excite": ideal})
    assert fit_on.n == cut == (2 * ideal.n) // 3 and held.n == ideal.n
    pred, m = predict(params, held, cut)
    assert not pred.scored[:cut].any() and pred.scored[cut:].all()
    assert m.pressure_piston_pa < 0.1e5 and m.position_m < 30e-6   # the true parameters
