"""The controller as a systemd service: the units verify, the settings file is strict,
READY=1 and the watchdog pings come from the loop, and stop when the loop is stalled."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from ddhcd_rt.config.params import ConfigError
from ddhcd_rt.runtime.systemd import read_settings

ROOT = Path(__file__).resolve().parents[2]
UNITS = ("ddhcd-controller.service", "ddhcd-plant-emulator.service", "ddhcd-vcan.service")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_units_verify(tmp_path):
    """``systemd-analyze verify`` is clean for every unit (with ExecStart pointing at this
    checkout's venv, as deploy/install.sh installs them)."""
    for name in UNITS:
        text = (ROOT / "deploy" / name).read_text()
        (tmp_path / name).write_text(text.replace("/opt/ddhcd/venv", sys.prefix))
    p = subprocess.run(["systemd-analyze", "verify", *(str(tmp_path / n) for n in UNITS)],
                       capture_output=True, text=True)
    assert p.returncode == 0 and not p.stderr.strip(), p.stderr


SANDBOX = ROOT / "tests" / "integration" / "unit_sandbox.py"


def _exposure(unit: Path) -> float:
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)],
                         capture_output=True, text=True)
    line = [ln for ln in out.stdout.splitlines() if "Overall exposure level" in ln]
    assert line, out.stdout + out.stderr
    return float(line[0].split(":")[1].split()[0])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
@pytest.mark.parametrize("name", ["ddhcd-controller.service", "ddhcd-plant-emulator.service",
                                  "ddhcd-vcan.service"])
def test_item5_units_expose_at_most_2_5(tmp_path, name):
    """``systemd-analyze security --offline=yes`` (issue 11, item 5: it was 3.6 and 5.1;
    issue 30, item 5: the vcan unit ran as root with none, 9.5)."""
    assert _exposure(ROOT / "deploy" / name) <= 2.5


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
    """Issue 30, item 5: ``Restart=on-failure`` with no exception restarted a bad config
    or gain set every second forever. The refusal codes (docs/operations.md, exit codes:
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




@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("useradd") is None,
                    reason="installs as root, with a system user")
def test_item5_the_documented_install_lets_the_service_user_read_its_config(tmp_path):
    """deploy/install.sh (named in both units): /etc/ddhcd root:ddhcd 0750 and its files
    0640, so the service user reads controller.toml and the gains (it could not: the
    directory was root:root 0750 and Restart= looped), but not the upload key."""
    import tempfile

    user = f"ddhcdt{uuid.uuid4().hex[:6]}"
    base = Path(tempfile.mkdtemp(prefix="ddhcd-install-", dir="/tmp"))
    base.chmod(0o755)  # the service user must be able to walk to its config
    etc, units = base / "etc-ddhcd", base / "units"
    try:
        p = subprocess.run(["bash", str(ROOT / "deploy" / "install.sh"), "--etc", str(etc),
                            "--user", user, "--units", str(units), "--prefix",
                            "/opt/ddhcd-test", "--no-venv", "--no-systemd", "--with-emulator"],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        assert (etc.stat().st_mode & 0o777) == 0o750
        assert ((etc / "gain.key").stat().st_mode & 0o777) == 0o600
        read = ("import sys; from ddhcd_rt.runtime.systemd import read_settings; "
                "s = read_settings(sys.argv[1]); open(s['gains']).read(); print(s['bus'])")
        as_user = ["setpriv", f"--reuid={user}", f"--regid={user}", "--clear-groups"]
        r = subprocess.run([*as_user, sys.executable, "-c", read, str(etc)],
                           capture_output=True, text=True, env={**os.environ, "HOME": "/"})
        assert r.returncode == 0 and r.stdout.strip() == "socketcan:can0", r.stderr
        key = subprocess.run([*as_user, "cat", str(etc / "gain.key")], capture_output=True)
        assert key.returncode != 0  # the key stays root's: the unit hands it over
        for u in ("ddhcd-controller.service", "ddhcd-plant-emulator.service"):
            text = (units / u).read_text()
            assert f"User={user}" in text and "ExecStart=/opt/ddhcd-test/venv/bin/" in text
        again = subprocess.run(["bash", str(ROOT / "deploy" / "install.sh"), "--etc", str(etc),
                                "--user", user, "--units", str(units), "--no-venv",
                                "--no-systemd"], capture_output=True, text=True, timeout=120)
        assert again.returncode == 0 and "made a new upload key" not in again.stdout
    finally:
        subprocess.run(["userdel", user], capture_output=True)
        subprocess.run(["groupdel", user], capture_output=True)
        shutil.rmtree(base, ignore_errors=True)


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

    from ddhcd_rt.ops.simulate import make_controller
    from ddhcd_rt.runtime.node import ControllerNode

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
