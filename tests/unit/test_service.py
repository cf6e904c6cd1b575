"""The controller as a systemd service, read and called in process: the units' settings
(capabilities, restart rules), the settings file is strict, the watchdog pings only
while the loop keeps its deadlines. systemd-analyze and the sandboxed processes are in
tests/integration/test_service_processes.py."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest

from ddhcd_rt.config.params import ConfigError
from ddhcd_rt.runtime.systemd import read_settings

ROOT = Path(__file__).resolve().parents[2]
UNITS = ("ddhcd-controller.service", "ddhcd-plant-emulator.service", "ddhcd-vcan.service")


def test_the_vcan_unit_has_only_net_admin():
    text = (ROOT / "deploy" / "ddhcd-vcan.service").read_text()
    caps = {ln.split("=", 1)[0]: ln.split("=", 1)[1] for ln in text.splitlines()
            if ln.startswith(("CapabilityBoundingSet=", "AmbientCapabilities="))}
    assert caps == {"CapabilityBoundingSet": "CAP_NET_ADMIN",
                    "AmbientCapabilities": "CAP_NET_ADMIN"}
    assert "DynamicUser=yes" in text and "User=root" not in text


@pytest.mark.parametrize("name, codes", [("ddhcd-controller.service", {2, 3}),
                                         ("ddhcd-plant-emulator.service", {2})])
def test_a_refusal_stops_the_unit_instead_of_a_restart_loop(name, codes):
    """``Restart=on-failure`` with no exception would restart a bad config or gain set
    every second forever. The refusal codes (docs/operations.md, exit codes:
    2 a bad argument, config or bus; 3 a gain set) end the unit; a crash still restarts."""
    from ddhcd_rt.core.errors import BusError, ConfigError, GainError, UsageError

    text = (ROOT / "deploy" / name).read_text()
    line = [ln for ln in text.splitlines() if ln.startswith("RestartPreventExitStatus=")]
    assert len(line) == 1 and {int(c) for c in line[0].split("=")[1].split()} == codes
    assert "Restart=on-failure" in text
    refusals = {ConfigError.exit_code, UsageError.exit_code, BusError.exit_code}
    if "controller" in name:
        refusals.add(GainError.exit_code)
    assert refusals == codes


def test_controller_unit_has_the_settings_the_issue_asks_for():
    text = (ROOT / "deploy" / "ddhcd-controller.service").read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "CPUSchedulingPolicy=fifo",
                 "LimitMEMLOCK=infinity", "User=ddhcd", "ProtectSystem=strict",
                 "NoNewPrivileges=yes", "StateDirectory=ddhcd", "CapabilityBoundingSet=",
                 "LoadCredential=gain-key:/etc/ddhcd/gain.key"):
        assert line in text, line
    assert "ReadWritePaths" not in text  # the state directory is the only writable place


def test_settings_file_is_strict(tmp_path):
    (tmp_path / "controller.toml").write_text('bus = "socketcan:can0"\ngains = "g.json"\n'
                                              'reference = "ramp.csv"\n')
    s = read_settings(tmp_path)
    assert s == {"bus": "socketcan:can0", "gains": str(tmp_path / "g.json"),
                 "reference": str(tmp_path / "ramp.csv")}
    (tmp_path / "controller.toml").write_text('reference = "sine"\n')
    assert read_settings(tmp_path) == {"reference": "sine"}
    (tmp_path / "controller.toml").write_text('buss = "socketcan:can0"\n')
    with pytest.raises(ConfigError, match="unknown key 'buss'"):
        read_settings(tmp_path)
    (tmp_path / "controller.toml").write_text('cpu = "one"\n')
    with pytest.raises(ConfigError, match="cpu must be int"):
        read_settings(tmp_path)


def test_watchdog_pings_only_while_deadlines_are_kept(params, gains):
    import can

    from ddhcd_rt.runtime.node import ControllerNode
    from ddhcd_rt.runtime.service import make_controller

    g = gains
    sent = []
    with can.Bus(interface="virtual", channel=f"wd-{uuid.uuid4().hex[:6]}") as bus:
        node = ControllerNode(make_controller(params, g, None), bus, hil=params.hil,
                              sample_period_s=0.002, notify=sent.append,
                              watchdog_interval_s=0.5)
        t = 100.0
        for samples, misses, pinged in ((250, 0, True), (500, 10, True), (750, 40, False),
                                        (750, 40, True), (1000, 300, False)):
            node.books.samples_run, node.sup.deadline_misses = samples, misses
            n = len(sent)
            t += 0.5
            node._periodic(t)
            assert (len(sent) > n) == pinged, (samples, misses, sent)


def test_the_controller_checks_with_the_key_the_upload_signs_with(tmp_path, monkeypatch):
    """``ddhcd run``'s key: --key (``none``: no key), the systemd credential, the
    settings' key, then the default file ``ddhcd gains upload`` signs with, when it
    exists; the two commands default to the same path."""
    from ddhcd_rt.cli.gains import DEFAULT_KEY as UPLOAD_DEFAULT
    from ddhcd_rt.core.paths import DEFAULT_KEY
    from ddhcd_rt.runtime.systemd import key_path

    assert UPLOAD_DEFAULT == DEFAULT_KEY
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    default = tmp_path / "gain.key"
    assert key_path(None, {}, default=str(default)) is None          # no file: no key
    default.write_bytes(b"k" * 32)
    assert key_path(None, {}, default=str(default)) == str(default)
    assert key_path("none", {}, default=str(default)) is None        # said: no key
    assert key_path(None, {"key": "/k/set"}, default=str(default)) == "/k/set"
    assert key_path(None, {"key": "none"}, default=str(default)) is None
    cred = tmp_path / "cred"
    cred.mkdir()
    (cred / "gain-key").write_bytes(b"c" * 32)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(cred))
    assert key_path(None, {"key": "/k/set"}, default=str(default)) == str(cred / "gain-key")
    assert key_path("/k/cli", {}, default=str(default)) == "/k/cli"   # the option wins
