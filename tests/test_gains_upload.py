"""Gain upload over CAN (ISO-TP, UDS-style services, HMAC with a one-time seed): each
class of bad upload is refused with its reason and the running set stays; a good one is
persisted, swapped without a bump, shown, rolled back; the store survives a kill."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import uuid

import can
import isotp
import numpy as np
import pytest

from ddhcd_rt import gainproto as gp
from ddhcd_rt.bus import open_bus
from ddhcd_rt.gainclient import GainClient
from ddhcd_rt.gains import gain_set_id, load
from ddhcd_rt.gainservice import attach, make_check
from ddhcd_rt.gainstore import GainStore
from ddhcd_rt.loopback import default_gains_path
from ddhcd_rt.node import ControllerNode
from ddhcd_rt.params import load_params
from ddhcd_rt.simulate import make_controller

DEFAULT = json.loads(default_gains_path().read_text())


@pytest.fixture(scope="module")
def soft_doc(tmp_path_factory):
    """A set designed with other LQR weights: the same drive, so the same fingerprint."""
    from ddhcd_rt.design.lqr import design

    d = tmp_path_factory.mktemp("soft")
    (d / "soft.toml").write_text("[control]\nr_piston = 0.3\nr_rod = 0.3\n")
    doc = design(load_params(d / "soft.toml"))
    assert doc["fingerprint"] == DEFAULT["fingerprint"] and doc["id"] != DEFAULT["id"]
    return doc


def _key(path):
    gp.write_key(path)
    return gp.load_key(path)


class Controller:
    """A controller node with its gain service on a private virtual bus, in a thread."""

    def __init__(self, params, tmp_path, key_file):
        self.channel = f"virtual:gains-{uuid.uuid4().hex[:8]}"
        g = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
        self.bus = can.Bus(interface="virtual", channel=self.channel.split(":", 1)[1])
        self.node = ControllerNode(make_controller(params, g, None), self.bus,
                                   sample_period_s=params.ddm.sample_period_s,
                                   n_chambers=params.ddm.chambers_per_bank,
                                   log=lambda s: None)
        self.store = GainStore(tmp_path / "state")
        self.service = attach(self.node, make_check(params, g), self.store, key_file,
                              "file:default", log=lambda s: None)
        self.t = threading.Thread(target=self.node.run)

    def __enter__(self):
        self.t.start()
        return self

    def __exit__(self, *exc):
        self.node.stop()
        self.t.join(timeout=10)
        self.bus.shutdown()


@pytest.fixture
def ctl(params, tmp_path):
    key_file = tmp_path / "key"
    key = _key(key_file)
    with Controller(params, tmp_path, str(key_file)) as c:
        c.key = key
        yield c


def _redo_id(doc):
    doc = json.loads(json.dumps(doc))
    doc["id"] = gain_set_id(doc)
    return doc


def _refused(ctl, fn, nrc, words):
    before = ctl.node.ctl.g.id
    with GainClient(ctl.channel, timeout_s=10) as c:
        with pytest.raises(gp.Refused) as ei:
            fn(c)
        info = c.show()
    assert ei.value.nrc == nrc, ei.value
    assert words in ei.value.reason, ei.value.reason
    assert ctl.node.ctl.g.id == before == info["active_id"]  # the running set stays
    assert sum(info["refused"].values()) >= 1 and info["last_refusal"]
    return ei.value


def test_good_upload_is_persisted_swapped_shown_and_rolled_back(ctl, soft_doc):
    with GainClient(ctl.channel) as c:
        out = c.upload(soft_doc, ctl.key)
        assert out["id"] == soft_doc["id"] and out["previous_id"] == DEFAULT["id"]
        info = c.show()
        assert info["active_id"] == soft_doc["id"] and info["source"] == "upload"
        assert ctl.node.ctl.g.id == soft_doc["id"]
        assert json.loads(ctl.store.active_path.read_text())["id"] == soft_doc["id"]
        assert json.loads((ctl.store.dir / "previous.json").read_text())["id"] == DEFAULT["id"]
        back = c.rollback(ctl.key)
        assert back["id"] == DEFAULT["id"] and c.show()["source"] == "rollback"
    assert ctl.node.ctl.g.id == DEFAULT["id"]
    assert json.loads((ctl.store.dir / "previous.json").read_text())["id"] == soft_doc["id"]
    assert [s["id"] for s in ctl.node.gain_switches] == [soft_doc["id"], DEFAULT["id"]]
    assert ctl.store.last_activation()["source"] == "rollback"


def test_wrong_key_is_refused(ctl, soft_doc, tmp_path):
    other = _key(tmp_path / "other")
    _refused(ctl, lambda c: c.upload(soft_doc, other), "invalid_key", "authentication failed")


def test_tampered_payload_is_refused(ctl, soft_doc):
    def tampered(c):
        payload = gp.pack_gains(soft_doc)
        head = bytes([gp.SID_WRITE]) + gp.DID_GAINS.to_bytes(2, "big")
        tag = gp.mac(ctl.key, c.seed(), head, payload)
        evil = bytearray(payload)
        evil[len(evil) // 2] ^= 0x01  # one bit changed on the way
        c.request(head + tag + bytes(evil))

    _refused(ctl, tampered, "invalid_key", "payload was changed")


def test_replayed_upload_is_refused(ctl, soft_doc):
    def replay(c):
        payload = gp.pack_gains(soft_doc)
        head = bytes([gp.SID_WRITE]) + gp.DID_GAINS.to_bytes(2, "big")
        req = head + gp.mac(ctl.key, c.seed(), head, payload) + payload
        c.request(req)  # accepted (staged) once
        c.request(req)  # the same bytes again: the seed is used up

    _refused(ctl, replay, "request_sequence_error", "no fresh seed")


def test_truncated_payload_is_refused(ctl, soft_doc):
    def truncated(c):
        payload = gp.pack_gains(soft_doc)[:-200]  # authentic, but cut short
        head = bytes([gp.SID_WRITE]) + gp.DID_GAINS.to_bytes(2, "big")
        c.request(head + gp.mac(ctl.key, c.seed(), head, payload) + payload)

    _refused(ctl, truncated, "request_out_of_range", "truncated")


def test_truncated_transfer_is_detected_and_counted(ctl):
    """An ISO-TP transfer that stops after its first frames: the controller times the
    transfer out, counts it, and answers the next request normally."""
    bus = open_bus(ctl.channel, receive_ids=(gp.GAIN_RESP,))
    try:
        # First Frame announcing 100 bytes, then one Consecutive Frame, then silence
        bus.send(can.Message(arbitration_id=0x700, data=bytes([0x10, 100, 0x2E, 0xD1, 0x02,
                                                              0, 0, 0]), is_extended_id=False))
        m = bus.recv(timeout=5)  # the controller's Flow Control: it started receiving
        assert m is not None and m.arbitration_id == 0x708 and m.data[0] >> 4 == 3
        bus.send(can.Message(arbitration_id=0x700, data=bytes([0x21] + [0] * 7),
                             is_extended_id=False))
    finally:
        bus.shutdown()
    t_end = time.monotonic() + 10
    while not ctl.service.transfer_errors and time.monotonic() < t_end:
        ctl.service._stop.wait(0.01)  # the controller's receive timeout is 1 s
    with GainClient(ctl.channel) as c:
        info = c.show()
    assert info["transfer_errors"] == {"transfer_incomplete": 1}
    assert "transfer_incomplete" in info["last_refusal"]
    assert info["active_id"] == DEFAULT["id"]


@pytest.mark.parametrize("edit, words", [
    (lambda d: d["gains"]["K_s"][0].__setitem__(0, float("nan")), "non-finite"),
    (lambda d: [row.pop() for row in d["gains"]["K_s"]], "wrong shape"),
    (lambda d: d["gains"].__setitem__("K_s", (-np.array(d["gains"]["K_s"])).tolist()),
     "unstable"),
    (lambda d: d.__setitem__("version", 99), "unknown version"),
], ids=["nan", "wrong_shape", "unstable", "version"])
def test_bad_gain_sets_are_refused_with_the_reason(ctl, edit, words):
    doc = json.loads(json.dumps(DEFAULT))
    edit(doc)
    _refused(ctl, lambda c: c.upload(_redo_id(doc), ctl.key), "request_out_of_range", words)


def test_foreign_fingerprint_is_refused(ctl, tmp_path):
    from ddhcd_rt.design.lqr import design

    (tmp_path / "heavy.toml").write_text("[cylinder]\nmass_kg = 2000\n")
    doc = design(load_params(tmp_path / "heavy.toml"))
    _refused(ctl, lambda c: c.upload(doc, ctl.key), "request_out_of_range", "fingerprint")


def test_foreign_design_model_is_refused(ctl):
    doc = json.loads(json.dumps(DEFAULT))
    doc["design"]["Ap"][0][0] *= 1.001  # a different plant smuggled in with the gains
    _refused(ctl, lambda c: c.upload(_redo_id(doc), ctl.key), "request_out_of_range",
             "design.Ap differs")


def test_controller_without_a_key_refuses_all_uploads(params, tmp_path, soft_doc):
    loose = tmp_path / "loose.key"
    loose.write_text(os.urandom(32).hex())
    loose.chmod(0o644)  # readable by others: not a secret any more
    with Controller(params, tmp_path, str(loose)) as c:
        e = _refused(c, lambda cl: cl.upload(soft_doc, gp.load_key(default_key(tmp_path))),
                     "security_access_denied", "readable by group or others")
        assert "no usable key" in e.reason


def default_key(tmp_path):
    p = tmp_path / "k"
    if not p.exists():
        gp.write_key(p)
    return p


def test_rollback_without_a_previous_set_is_refused(ctl):
    _refused(ctl, lambda c: c.rollback(ctl.key), "conditions_not_correct", "no previous set")


def test_adopt_is_bumpless(params, soft_doc):
    """Swapping gains mid-run leaves the fractions at the swap state unchanged."""
    from ddhcd_rt.controller import Sample
    from ddhcd_rt.gains import validate

    g0 = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
    g1 = validate(soft_doc, params.fingerprint(), params.ddm.sample_period_s)
    c = make_controller(params, g0, None)
    c.reset(Sample(0, 40e5, 40e5, 0.08))
    for k in range(200):
        c.step(Sample(k, 41e5 + 1e3 * k, 40e5, 0.08 + 1e-5 * k))
    u_old, u_new = c.adopt(g1)
    assert np.abs(u_old).max() > 1e-3  # a state where the law does something
    assert np.allclose(u_old, u_new, atol=1e-12)
    assert c.g.id == soft_doc["id"]


KILL_AT = r"""
import os, signal, sys, json
from ddhcd_rt.gainstore import GainStore
n, which = int(sys.argv[2]), sys.argv[3]
real = getattr(os, which)
calls = [0]
def hooked(*a, **k):
    calls[0] += 1
    if calls[0] == n:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(*a, **k)
setattr(os, which, hooked)
GainStore(sys.argv[1]).commit(json.loads(sys.stdin.read()), "upload")
"""


@pytest.mark.parametrize("which, n", [("fsync", 1), ("replace", 1), ("fsync", 2),
                                      ("fsync", 3), ("replace", 2), ("fsync", 4)])
def test_a_kill_while_persisting_leaves_a_valid_active_set(params, tmp_path, soft_doc,
                                                            which, n):
    store = GainStore(tmp_path / "state")
    store.commit(DEFAULT, "file")
    p = subprocess.run([sys.executable, "-c", KILL_AT, str(store.dir), str(n), which],
                       input=json.dumps(soft_doc), text=True)
    assert p.returncode == -9  # it was killed where asked
    g = store.load_active(params.fingerprint(), params.ddm.sample_period_s)
    assert g is not None and g.id in (DEFAULT["id"], soft_doc["id"])
    # a later commit still works over whatever the kill left
    store.commit(soft_doc, "upload")
    assert store.load_active(params.fingerprint(), params.ddm.sample_period_s).id == soft_doc["id"]


def test_isotp_address_is_the_dbc_pair():
    a, b = gp.controller_address(), gp.tool_address()
    assert a.get_tx_arbitration_id(isotp.TargetAddressType.Physical) == 0x708
    assert b.get_tx_arbitration_id(isotp.TargetAddressType.Physical) == 0x700


def test_upload_during_a_running_loopback(tmp_path, soft_doc, wait_for_command):
    """Controller and plant emulator as two processes (udp_multicast, lock-step), the CLI
    as a third: the upload switches at the sample it reports, without a bump or a missed
    deadline there; ``status`` shows the new id; a restarted controller comes back with it."""
    import random

    from ddhcd_rt.loopback import loopback

    bus = f"udp_multicast:239.255.{random.randint(0, 255)}.{random.randint(1, 254)}"
    key, state = tmp_path / "key", tmp_path / "state"
    gp.write_key(key)
    (tmp_path / "soft.json").write_text(json.dumps(soft_doc))
    res = {}
    t = threading.Thread(target=lambda: res.setdefault("out", loopback(
        # lock-step runs about 2000 samples/s here: 10 000 samples leave the loop running
        # through the upload (~1.7 s) and the status read (<= 1.5 s) after it
        bus=bus, duration_s=20.0, lockstep=True, offline=False,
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
    assert not [k for k in c["miss_samples"] if abs(k - sw[0]["sample"]) <= 50]
    assert out["missing_commands"] == 0 and out["rejected_frames"]["controller"] == {}
    # after a restart the controller comes back with the uploaded set
    again = subprocess.run([*cli, "run", "--bus", f"virtual:{uuid.uuid4().hex[:8]}",
                            "--state-dir", str(state), "--gains", str(default_gains_path()),
                            "--duration", "0.3", "--summary", str(tmp_path / "s.json")],
                           capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["gains_id"] == soft_doc["id"] and s["gain_service"]["source"] == "persisted"


def test_activation_the_loop_does_not_take_is_refused(params, tmp_path, soft_doc):
    """A loop that does not reach a sample boundary in time (stalled): the activation is
    answered with a refusal, and the running set is reported as still active."""
    from ddhcd_rt.gainservice import GainService

    g0 = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
    key = _key(tmp_path / "key")
    svc = GainService(None, key=key, key_problem="", store=GainStore(tmp_path / "s"),
                      check=make_check(params, g0), swap=lambda g, s: -1,
                      active=lambda: g0, source="file", log=lambda s: None)

    def seed():
        return svc.handle(bytes([gp.SID_SECURITY, 1]))[2:]

    payload = gp.pack_gains(soft_doc)
    head = bytes([gp.SID_WRITE, 0xD1, 0x02])
    assert svc.handle(head + gp.mac(key, seed(), head, payload) + payload)[0] == 0x6E
    act = bytes([gp.SID_ROUTINE, 0x01, 0xFF, 0x00])
    resp = svc.handle(act + gp.mac(key, seed(), act))
    assert resp[:3] == bytes([0x7F, gp.SID_ROUTINE, gp.NRC["conditions_not_correct"]])
    assert f"{g0.id} stays active" in resp[3:].decode()
    assert svc.info()["active_id"] == g0.id and svc.accepted == 0


def test_a_swap_the_loop_never_takes_is_withdrawn(params, soft_doc):
    from ddhcd_rt.gains import validate

    g0 = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
    g1 = validate(soft_doc, params.fingerprint(), params.ddm.sample_period_s)
    with can.Bus(interface="virtual", channel=f"swap-{uuid.uuid4().hex[:6]}") as bus:
        node = ControllerNode(make_controller(params, g0, None), bus, sample_period_s=0.002,
                              n_chambers=20, log=lambda s: None)  # its loop is not running
        assert node.request_swap(g1, "upload", timeout_s=0.05) == -1
        assert node._swap is None and node.ctl.g.id == g0.id
        node._apply_swap(7)  # a loop iteration after the withdrawal changes nothing
        assert node.ctl.g.id == g0.id and node.gain_switches == []
