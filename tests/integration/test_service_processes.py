"""The controller as a service, as processes: READY=1 and the watchdog pings come from the
loop and stop while it is stalled; each node keeps SCHED_FIFO and mlock under its unit's
system-call sandbox."""

from __future__ import annotations

import json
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

from ddhcd_rt.control import law as law_module
from ddhcd_rt.control.gains import default_gains_path

ROOT = Path(__file__).resolve().parents[2]
UNITS = ("ddhcd-controller.service", "ddhcd-plant-emulator.service", "ddhcd-vcan.service")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None or os.geteuid() != 0,
                    reason="needs systemd-analyze (the filter tables) and root (SCHED_FIFO)")
@pytest.mark.parametrize("name, argv, grants", [
    ("ddhcd-controller.service",
     ["-m", "ddhcd_rt.cli", "run", "--bus", "virtual:sbx", "--gains",
      str(default_gains_path()), "--duration", "0.5", "--rt-priority", "50", "--cpu", "0"],
     "SCHED_FIFO 50, pinned to CPU 0, memory locked"),
    ("ddhcd-plant-emulator.service",
     ["-m", "plant_emulator.cli", "run", "--bus", "virtual:sbx", "--duration", "0.2",
      "--rt-priority", "49", "--cpu", "0"], "SCHED_FIFO 49, pinned to CPU 0, memory locked"),
])
def test_sched_fifo_and_mlock_work_under_the_units_system_call_filter(tmp_path, name, argv,
                                                                      grants):
    """Each node runs under its unit's sandbox (SystemCallFilter=,
    RestrictAddressFamilies=, MemoryDenyWriteExecute=, NoNewPrivileges= as systemd
    applies them, tests/integration/unit_sandbox.py) and still gets its real-time
    settings; the sandbox bites (a UDP socket is refused)."""
    unit = str(ROOT / "deploy" / name)
    p = subprocess.run([sys.executable, str(SANDBOX), unit, "--", sys.executable, *argv,
                        "--summary", str(tmp_path / "s.json")], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert grants in p.stderr, p.stderr
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["node"] in ("controller", "rig")
    if summary["node"] == "controller" and law_module._LAWCORE is not None:
        # the compiled law loads under MemoryDenyWriteExecute=yes (no JIT), and says so
        assert "law: compiled (" in p.stderr and summary["law"] == "compiled", p.stderr
    udp = subprocess.run([sys.executable, str(SANDBOX), unit, "--", sys.executable, "-c",
                          "import socket; socket.socket(socket.AF_INET, socket.SOCK_DGRAM)"],
                         capture_output=True, text=True, timeout=60)
    assert udp.returncode != 0 and "Operation not permitted" in udp.stderr

SANDBOX = ROOT / "tests" / "integration" / "unit_sandbox.py"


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


def _exposure(unit: Path) -> float:
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)],
                         capture_output=True, text=True)
    line = [ln for ln in out.stdout.splitlines() if "Overall exposure level" in ln]
    assert line, out.stdout + out.stderr
    return float(line[0].split(":")[1].split()[0])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
@pytest.mark.parametrize("name", ["ddhcd-controller.service", "ddhcd-plant-emulator.service",
                                  "ddhcd-vcan.service"])
def test_units_expose_at_most_2_5(tmp_path, name):
    """``systemd-analyze security --offline=yes`` of each unit (docs/operations.md has
    each unit's figure)."""
    assert _exposure(ROOT / "deploy" / name) <= 2.5


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("useradd") is None,
                    reason="installs as root, with a system user")
def test_the_documented_install_lets_the_service_user_read_its_config(tmp_path):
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
