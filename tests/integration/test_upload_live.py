"""Gain upload over CAN (ISO-TP, UDS-style services, HMAC with a one-time seed): each
class of bad upload is refused with its reason and the running set stays; a good one is
persisted, swapped without a bump, shown, rolled back; the store survives a kill."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import uuid

import pytest

from ddhcd_rt.control.gains import default_gains_path
from ddhcd_rt.wire import gain_transfer as gp

#: lock-step runs: no node in real time (they may run beside another test)
pytestmark = pytest.mark.offline

DEFAULT = json.loads(default_gains_path().read_text())


def test_upload_during_a_running_loopback(tmp_path, soft_doc, wait_for_command):
    """Controller and plant emulator as two processes (udp_multicast, lock-step), the CLI
    as a third: the upload (the paper's law over the shipped servo form) switches at the
    sample it reports, without a bump or a missed deadline there; ``status`` shows the new
    id; a restarted controller comes back with it."""
    import random

    from ddhcd_rt.ops.loopback import loopback

    bus = f"udp_multicast:239.255.{random.randint(0, 255)}.{random.randint(1, 254)}"
    key, state = tmp_path / "key", tmp_path / "state"
    gp.write_key(key)
    (tmp_path / "soft.json").write_text(json.dumps(soft_doc))
    res, done = {}, threading.Event()
    t = threading.Thread(target=lambda: res.setdefault("out", loopback(
        # the loop runs until the status is read (then ``done``); 10 000 samples only
        # bound it (lock-step runs about 2000 samples/s here)
        bus=bus, duration_s=20.0, lockstep=True, offline=False, stop=done,
        # SCHED_FIFO for the controller (root: CI; elsewhere it says it was not granted):
        # the two CLI processes started below would otherwise preempt it on a 2-core
        # machine, and an OS preemption is not what this test is about
        extra_ctl_args=("--state-dir", str(state), "--key", str(key), "--rt-priority", "50"))))
    t.start()
    wait_for_command(bus, 300, timeout_s=120)  # the loop runs
    cli = [sys.executable, "-m", "ddhcd_rt.cli"]
    up = subprocess.run([*cli, "gains", "upload", str(tmp_path / "soft.json"), "--bus", bus,
                         "--key", str(key), "--json"], capture_output=True, text=True)
    assert up.returncode == 0, up.stderr
    got = json.loads(up.stdout)
    st = subprocess.run([*cli, "status", "--bus", bus, "--json"], capture_output=True,
                        text=True)
    done.set()
    t.join(timeout=300)
    out = res["out"]
    assert out["ok"], out.get("stderr")
    status = json.loads(st.stdout)
    assert status["controller"]["gains_id"] == soft_doc["id"]
    assert status["controller"]["state"] == "RUN" and status["rig"]["samples"] > 0
    c = out["controller"]
    sw = c["gain_switches"]
    assert [s["id"] for s in sw] == [soft_doc["id"]] and sw[0]["sample"] == \
        got["active_from_sample"] > 300
    assert sw[0]["bump"] < 1e-9
    # the sample whose step made the swap kept its deadline (a miss elsewhere near it would
    # be the platform's: this VM stalls a thread for over 1 ms about once a second)
    assert sw[0]["sample"] - 1 not in c["miss_samples"]
    assert out["missing_commands"] == 0 and out["rejected_frames"]["controller"] == {}
    # after a restart the controller comes back with the uploaded set
    again = subprocess.run([*cli, "run", "--bus", f"virtual:{uuid.uuid4().hex[:8]}",
                            "--state-dir", str(state), "--gains", str(default_gains_path()),
                            "--duration", "0.3", "--summary", str(tmp_path / "s.json")],
                           capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["gains_id"] == soft_doc["id"] and s["gain_service"]["source"] == "persisted"
