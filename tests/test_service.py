"""The controller as a systemd service: the units verify, the settings file is strict,
READY=1 and the watchdog pings come from the loop, and stop when the loop is stalled."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from ddhcd_rt.loopback import default_gains_path
from ddhcd_rt.params import ConfigError
from ddhcd_rt.service import read_settings

ROOT = Path(__file__).resolve().parents[1]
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


def _notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    return s, path


def _next(sock, want, timeout):
    """The next datagram containing ``want`` within ``timeout`` s, else None."""
    t_end = time.monotonic() + timeout
    while (rem := t_end - time.monotonic()) > 0:
        sock.settimeout(rem)
        try:
            msg = sock.recv(4096).decode()
        except TimeoutError:
            return None
        if want in msg:
            return msg
    return None


def test_ready_and_watchdog_pings_stop_while_the_loop_is_stalled(tmp_path):
    sock, path = _notify_socket(tmp_path)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="400000")  # ping every 0.2 s
    proc = subprocess.Popen([sys.executable, "-m", "ddhcd_rt.cli", "run", "--bus",
                             f"virtual:wd-{uuid.uuid4().hex[:6]}", "--gains",
                             str(default_gains_path()), "--duration", "120"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        assert _next(sock, "READY=1", 60) is not None
        assert _next(sock, "WATCHDOG=1", 2.0) is not None  # the loop pings
        assert _next(sock, "WATCHDOG=1", 2.0) is not None
        proc.send_signal(signal.SIGSTOP)
        try:
            sock.settimeout(0.3)  # a ping already in flight may still come
            try:
                while True:
                    sock.recv(4096)
            except TimeoutError:
                pass
            # stalled: five ping intervals without a ping (systemd would restart it)
            assert _next(sock, "WATCHDOG=1", 1.0) is None
        finally:
            proc.send_signal(signal.SIGCONT)
        assert _next(sock, "WATCHDOG=1", 2.0) is not None  # going again
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        sock.close()


def test_watchdog_pings_only_while_deadlines_are_kept(params):
    import can

    from ddhcd_rt.gains import load
    from ddhcd_rt.node import ControllerNode
    from ddhcd_rt.simulate import make_controller

    g = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
    sent = []
    with can.Bus(interface="virtual", channel=f"wd-{uuid.uuid4().hex[:6]}") as bus:
        node = ControllerNode(make_controller(params, g, None), bus, sample_period_s=0.002,
                              n_chambers=20, notify=sent.append, watchdog_interval_s=0.5,
                              log=lambda s: None)
        t = 100.0
        for samples, misses, pinged in ((250, 0, True), (500, 10, True), (750, 40, False),
                                        (750, 40, True), (1000, 300, False)):
            node.samples_run, node.deadline_misses = samples, misses
            n = len(sent)
            t += 0.5
            node._periodic(t)
            assert (len(sent) > n) == pinged, (samples, misses, sent)
