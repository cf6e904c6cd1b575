"""Inputs that once crashed a command: each gets one line that says what is
wrong (exit 2 for a bad argument or config, 3 for a gain set), or is taken as it is;
no traceback."""

from __future__ import annotations

import json
import math

import pytest

from ddhcd_rt.cli import main
from ddhcd_rt.config.params import default_params
from ddhcd_rt.control.gains import default_gains_path, load
from ddhcd_rt.control.references import position_reference
from ddhcd_rt.core.errors import ConfigError, GainError


def _csv(tmp_path, rows):
    p = tmp_path / "ref.csv"
    p.write_text("t_s,position_m\n" + "".join(f"{t},{x}\n" for t, x in rows))
    return p


@pytest.mark.parametrize("rows", [[(0, 0.10), (1, 0.15)],
                                  [(0, 0.10), (1, 0.15), (2, 0.12)],
                                  [(0, 0.10), (0.5, 0.11), (1, 0.15), (2, 0.12)]])
def test_a_reference_of_two_to_four_rows_is_fitted_with_its_jerk(tmp_path, rows):
    """2 and 3 rows raised "Order of derivative (n = 3) must be <= order of spline":
    the law needs the jerk. The cubic through the rows starts and ends at rest."""
    ref = position_reference(default_params(), str(_csv(tmp_path, rows)))
    for t, x in rows:
        assert ref.jet(t)[0] == pytest.approx(x, abs=1e-12)
    assert ref.jet(rows[0][0] + 1e-9)[1] == pytest.approx(0.0, abs=1e-6)  # at rest
    mid = 0.5 * (rows[0][0] + rows[1][0])
    assert all(math.isfinite(v) for v in ref.jet(mid)) and ref.jet(mid)[1] > 0


def test_a_reference_that_cannot_be_fitted_is_refused_in_one_line(tmp_path):
    """5 rows with a 1e9 s gap: "Seems like the problem is ill-posed" from scipy."""
    p = _csv(tmp_path, [(0, 0.1), (1, 0.11), (2, 0.12), (1e9, 0.13), (2e9, 0.1)])
    with pytest.raises(ConfigError, match="ref.csv"):
        position_reference(default_params(), str(p))


@pytest.mark.parametrize("digits", [400, 5000])
def test_a_huge_integer_in_a_gain_file_is_refused(tmp_path, digits):
    """A 400-digit spectral radius overflowed a float conversion, 5000 digits exceeded
    Python's limit for int(str): both were tracebacks in simulate, run and upload."""
    doc = default_gains_path().read_text()
    d = json.loads(doc)
    text = json.dumps(d).replace(json.dumps(d["spectral_radius"]), "9" * digits, 1)
    f = tmp_path / "big.json"
    f.write_text(text)
    p = default_params()
    with pytest.raises(GainError, match=f"{digits} digits"):
        load(f, p.fingerprint(), p.ddm.sample_period_s)


def test_a_huge_integer_in_the_active_set_falls_back_to_the_previous(tmp_path, params,
                                                                      caplog):
    """In active.json it crashed ``ddhcd run --state-dir`` before it tried previous.json
    (the service restart-looped): now the active set is unusable, the previous one runs."""
    from ddhcd_rt.runtime.gain_server import make_check
    from ddhcd_rt.runtime.gain_store import ACTIVE, PREVIOUS, GainStore

    good = default_gains_path().read_bytes()
    radius = json.dumps(json.loads(good)["spectral_radius"])
    (tmp_path / ACTIVE).write_text(good.decode().replace(radius, "9" * 400, 1))
    assert "9" * 400 in (tmp_path / ACTIVE).read_text()
    (tmp_path / PREVIOUS).write_bytes(good)
    with caplog.at_level("WARNING"):
        g = GainStore(tmp_path).load_active(make_check(params))
    assert g is not None and g.id == json.loads(good)["id"]
    assert "active.json unusable (an integer of 400 digits" in caplog.text


def _cli(argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's refusal
        rc = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


@pytest.mark.parametrize("argv, says", [
    (["loopback", "--fault", "drop", "--lockstep"], "real time"),
    (["loopback", "--reference", "nosuch"], "nosuch"),
    (["live", "--bus", "virtual:x", "--port", "-1"], "must be >= 0"),
    (["live", "--bus", "virtual:x", "--port", "99999"], "0..65535"),
    (["run", "--bus", "virtual:x", "--gains", str(default_gains_path()), "--cpu", "-1"],
     "must be >= 0"),
    (["run", "--bus", "virtual:x", "--gains", str(default_gains_path()), "--cpu", "4096"],
     "this machine has CPUs"),
    (["run", "--bus", "virtual:x", "--gains", str(default_gains_path()),
      "--cpu-latency", "-5"], "must be >= 0"),
])
def test_bad_arguments_are_one_line_and_exit_2(argv, says, capsys):
    rc, err = _cli(argv, capsys)
    assert rc == 2 and says in err, err


def test_a_host_that_does_not_resolve_is_one_line(capsys):
    pytest.importorskip("foxglove")
    rc, err = _cli(["live", "--bus", "virtual:x", "--host", "nosuchhost.invalid",
                    "--port", "0", "--duration", "0.1"], capsys)
    assert rc == 2 and "nosuchhost.invalid" in err, err


def test_a_negative_latency_in_controller_toml_is_refused(tmp_path, capsys):
    (tmp_path / "controller.toml").write_text("cpu_latency_us = -5\n")
    rc, err = _cli(["run", "--bus", "virtual:x", "--gains", str(default_gains_path()),
                    "--etc", str(tmp_path), "--duration", "0.1"], capsys)
    assert rc == 2 and "cpu_latency_us must be >= 0" in err, err


def test_an_unknown_law_in_controller_toml_is_refused(tmp_path, capsys):
    (tmp_path / "controller.toml").write_text('law = "fast"\n')
    rc, err = _cli(["run", "--bus", "virtual:x", "--gains", str(default_gains_path()),
                    "--etc", str(tmp_path), "--duration", "0.1"], capsys)
    assert rc == 2 and "law must be auto, compiled or python, got 'fast'" in err, err


@pytest.mark.parametrize("suffix, head", [(".blf", b""), (".blf", b"LOGG"), (".mf4", b"")])
def test_plot_of_a_corrupt_log_is_one_line(tmp_path, capsys, suffix, head):
    pytest.importorskip("matplotlib")
    if suffix == ".mf4":
        pytest.importorskip("asammdf")
    f = tmp_path / f"bad{suffix}"
    f.write_bytes(head + bytes(range(256)) * 8)
    rc, err = _cli(["plot", str(f), "--out", str(tmp_path / "x.png")], capsys)
    assert rc == 2 and str(f) in err, err


def test_a_drive_whose_frames_do_not_fit_the_bus_is_refused(tmp_path):
    """``chambers_per_bank = 40`` was accepted while its four frames in every 1 ms sample
    (~570 kbit/s) are more than a 500 kbit/s bus carries; on a 1 Mbit/s bus it fits."""
    from ddhcd_rt.config.params import load_params

    cfg = tmp_path / "c40.toml"
    cfg.write_text("[ddm]\nchambers_per_bank = 40\n")
    with pytest.raises(ConfigError, match=r"bus_bitrate_bit_s: .* \(11\d% of 500 kbit/s"):
        load_params(cfg)
    cfg.write_text("[ddm]\nchambers_per_bank = 40\n[hil]\nbus_bitrate_bit_s = 1000000.0\n")
    assert load_params(cfg).ddm.chambers_per_bank == 40
    assert default_params().hil.bus_bitrate_bit_s == 500000.0   # the default drive fits
