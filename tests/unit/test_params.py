"""The parameter file: defaults, overrides, and bad configs refused with the key named."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ddhcd_rt.config.params import ConfigError, default_params, load_params


def write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "c.toml"
    f.write_text(text)
    return f


def test_defaults_hold_the_paper_tables(params):
    c, d = params.cylinder, params.ddm
    assert c.mass_kg == 1316 and c.spring_n_per_m == 81367
    assert math.isclose(c.area_piston_m2, 31.17e-4) and math.isclose(c.area_rod_m2, 21.55e-4)
    assert d.chambers_per_bank == 20 and d.speed_rpm == 1500
    # derived numbers quoted in the notes
    assert math.isclose(d.sample_period_s, 2e-3, rel_tol=1e-12)
    assert math.isclose(math.degrees(d.sample_angle_rad), 18.0)
    assert math.isclose(math.degrees(d.valve_lead_rad), 27.0)
    assert math.isclose(math.degrees(d.decision_angle_rad), 337.7 - 27.0)


def test_override_subset(tmp_path):
    p = load_params(write(tmp_path, "[ddm]\nspeed_rpm = 150\n"))
    assert p.ddm.speed_rpm == 150
    assert math.isclose(p.ddm.sample_period_s, 20e-3)
    assert p.cylinder == default_params().cylinder


def test_fingerprint_follows_physics_not_step(tmp_path):
    base = default_params().fingerprint()
    assert load_params(write(tmp_path, "[simulation]\nstep_s = 1e-5\n")).fingerprint() == base
    assert load_params(write(tmp_path, "[cylinder]\nmass_kg = 2000\n")).fingerprint() != base


@pytest.mark.parametrize(("text", "key", "reason"), [
    ("[cylinder]\nmas_kg = 1\n", "cylinder.mas_kg", "unknown key"),
    ("[cylinderz]\nmass_kg = 1\n", "cylinderz", "unknown section"),
    ("[cylinder]\nmass_kg = 'heavy'\n", "cylinder.mass_kg", "expected a number"),
    ("[ddm]\nchambers_per_bank = 20.5\n", "ddm.chambers_per_bank", "expected an integer"),
    ("[cylinder]\ndead_volume_piston_m3 = 0\n", "cylinder.dead_volume_piston_m3", "positive"),
    ("[accumulator]\nvolume_rod_m3 = -3e-3\n", "accumulator.volume_rod_m3", "positive"),
    ("[ddm]\nangle_hpv_pump_deg = 360\n", "ddm.angle_hpv_pump_deg", "[0, 360)"),
    ("[ddm]\nangle_lpv_motor_deg = -1\n", "ddm.angle_lpv_motor_deg", "[0, 360)"),
    ("[ddm]\nchambers_per_bank = 19\n", "ddm.chambers_per_bank", "even"),
    ("[cylinder]\nstroke_m = 0.3\n", "cylinder.stroke_m", "positive"),
    ("[oil]\nair_fraction = 1.5\n", "oil.air_fraction", "[0, 1)"),
    ("[ddm]\nspeed_rpm = true\n", "ddm.speed_rpm", "expected a number"),
    ("[ddm\n", "c.toml", "not valid TOML"),
])
def test_bad_config_names_key_and_reason(tmp_path, text, key, reason):
    with pytest.raises(ConfigError) as exc:
        load_params(write(tmp_path, text))
    assert key in str(exc.value)
    assert reason in str(exc.value)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_params(tmp_path / "nope.toml")


def test_cli_refuses_bad_config(tmp_path, capsys):
    from plant_emulator.cli import main

    rc = main(["openloop", "--duration", "0.01", "--config",
               str(write(tmp_path, "[ddm]\nvalve_time_s = 0\n"))])
    assert rc == 2
    assert "ddm.valve_time_s" in capsys.readouterr().err


def test_progress_bars_only_on_a_terminal_and_never_with_json(monkeypatch):
    """Long commands show a tqdm bar on stderr when it is a terminal; with --json or
    without a terminal (a service, a pipe, CI) the items pass through untouched."""
    import io
    import sys

    from ddhcd_rt.config.args import progress

    items = [1, 2, 3]
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal
    assert progress(items, desc="x") is items

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert progress(items, desc="x", quiet=True) is items
    bar = progress(items, desc="faults")
    assert list(bar) == items and bar is not items
    assert "faults" in tty.getvalue()
