"""Gain uploads to a controller node running in a thread, over ISO-TP on a virtual bus:
the whole exchange through GainClient, each refusal with its reason, persisting killed
half way, two tools on one bus. The service's rules without a bus are in
tests/unit/test_gains_upload.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import uuid

import can
import numpy as np
import pytest

from ddhcd_rt.config.params import load_params
from ddhcd_rt.control.gains import default_gains_path, gain_set_id
from ddhcd_rt.ops.gain_client import GainClient
from ddhcd_rt.runtime.gain_server import gain_service, make_check
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire import gain_transfer as gp
from ddhcd_rt.wire.bus import open_bus

#: the node here has no rig: no samples and no deadlines, nothing in real time; what
#: paces the uploads is the service's own transfer (it may run beside another test)
pytestmark = pytest.mark.offline

DEFAULT = json.loads(default_gains_path().read_text())
DOWNLOAD = bytes([gp.SID_DOWNLOAD])


KILL_AT = r"""
import os, signal, sys, json
from ddhcd_rt.runtime.gain_store import GainStore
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


def _key(path):
    gp.write_key(path)
    return gp.load_key(path)


class Controller:
    """A controller node with its gain service on a private virtual bus, in a thread."""

    def __init__(self, params, gains, tmp_path, key_file):
        self.channel = f"virtual:gains-{uuid.uuid4().hex[:8]}"
        g = gains
        self.bus = can.Bus(interface="virtual", channel=self.channel.split(":", 1)[1])
        self.store = GainStore(tmp_path / "state")
        ctl, swaps = make_controller(params, g, None), GainSwaps()
        self.service = gain_service(make_check(params, g), self.store, key_file,
                                    "file:default", self.channel, swaps, lambda: ctl.g)
        self.node = ControllerNode(ctl, self.bus, hil=params.hil,
                                   sample_period_s=params.ddm.sample_period_s,
                                   gain_service=self.service, swaps=swaps)
        self.t = threading.Thread(target=self.node.run)

    def __enter__(self):
        self.t.start()
        return self

    def __exit__(self, *exc):
        self.node.stop()
        self.t.join(timeout=10)
        self.bus.shutdown()


@pytest.fixture
def ctl(params, gains, tmp_path):
    key_file = tmp_path / "key"
    key = _key(key_file)
    with Controller(params, gains, tmp_path, str(key_file)) as c:
        c.key = key
        yield c


def _redo_id(doc):
    doc = json.loads(json.dumps(doc))
    doc["id"] = gain_set_id(doc)
    return doc


def _refused(ctl, fn, nrc, words, key=None):
    before = ctl.node.ctl.g.id
    with GainClient(ctl.channel, timeout_s=10, key=ctl.key if key is None else key) as c:
        with pytest.raises(gp.Refused) as ei:
            fn(c)
        c.key = ctl.key
        info = c.show()
    assert ei.value.nrc == nrc, ei.value
    assert words in ei.value.reason, ei.value.reason
    assert ctl.node.ctl.g.id == before == info["active_id"]  # the running set stays
    assert sum(info["refused"].values()) >= 1 and info["last_refusal"]
    return ei.value


def test_good_upload_is_persisted_swapped_shown_and_rolled_back(ctl, soft_doc):
    with GainClient(ctl.channel, key=ctl.key) as c:
        out = c.upload(soft_doc)
        assert out["id"] == soft_doc["id"] and out["previous_id"] == DEFAULT["id"]
        info = c.show()
        assert info["active_id"] == soft_doc["id"] and info["source"] == "upload"
        assert ctl.node.ctl.g.id == soft_doc["id"]
        assert json.loads(ctl.store.active_path.read_text())["id"] == soft_doc["id"]
        assert json.loads((ctl.store.dir / "previous.json").read_text())["id"] == DEFAULT["id"]
        back = c.rollback()
        assert back["id"] == DEFAULT["id"] and c.show()["source"] == "rollback"
    assert ctl.node.ctl.g.id == DEFAULT["id"]
    assert json.loads((ctl.store.dir / "previous.json").read_text())["id"] == soft_doc["id"]
    assert [s["id"] for s in ctl.node.swaps.switches] == [soft_doc["id"], DEFAULT["id"]]
    assert ctl.store.last_activation()["source"] == "rollback"


def test_wrong_key_is_refused(ctl, soft_doc, tmp_path):
    other = _key(tmp_path / "other")
    with GainClient(ctl.channel, timeout_s=10, key=other) as c, \
            pytest.raises(gp.Refused) as ei:
        c.upload(soft_doc)
    # the controller's answers are signed with its key: a tool with another key cannot
    # trust even the seed, and says so
    assert ei.value.nrc == "not_authentic"
    assert ctl.node.ctl.g.id == DEFAULT["id"]


def test_tampered_payload_is_refused(ctl, soft_doc):
    def tampered(c):
        req = bytearray(c.build(DOWNLOAD, gp.announce(gp.pack_gains(soft_doc)), signed=True))
        req[-5] ^= 0x01  # one bit of the announced SHA-256 changed on the way
        c.send(bytes(req))

    _refused(ctl, tampered, "invalid_key", "request was changed")


def test_replayed_upload_is_refused(ctl, soft_doc):
    def replay(c):
        req = c.build(DOWNLOAD, gp.announce(gp.pack_gains(soft_doc)), signed=True)
        c.send(req)  # accepted once
        c.send(req)  # the same bytes again: the seed is used up

    _refused(ctl, replay, "request_sequence_error", "no seed for this client")


def test_truncated_payload_is_refused(ctl, soft_doc):
    def truncated(c):
        c.write(gp.pack_gains(soft_doc)[:-200])  # authentic, but cut short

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
    while not ctl.service.transport.transfer_errors and time.monotonic() < t_end:
        ctl.service.transport._stop.wait(0.01)  # the controller's receive timeout is 1 s
    with GainClient(ctl.channel, key=ctl.key) as c:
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
    _refused(ctl, lambda c: c.upload(_redo_id(doc)), "request_out_of_range", words)


def test_foreign_fingerprint_is_refused(ctl, tmp_path):
    from ddhcd_rt.design.lqr import design

    (tmp_path / "heavy.toml").write_text("[cylinder]\nmass_kg = 2000\n")
    doc = design(load_params(tmp_path / "heavy.toml"))
    _refused(ctl, lambda c: c.upload(doc), "request_out_of_range", "fingerprint")


def test_foreign_design_model_is_refused(ctl):
    doc = json.loads(json.dumps(DEFAULT))
    doc["design"]["Ap"][0][0] *= 1.001  # a different plant smuggled in with the gains
    _refused(ctl, lambda c: c.upload(_redo_id(doc)), "request_out_of_range",
             "design.Ap differs")


def test_controller_without_a_key_refuses_all_uploads(params, gains, tmp_path, soft_doc):
    loose = tmp_path / "loose.key"
    loose.write_text(os.urandom(32).hex())
    loose.chmod(0o644)  # readable by others: not a secret any more
    with Controller(params, gains, tmp_path, str(loose)) as c:
        with GainClient(c.channel, timeout_s=10) as cl:  # no key: unsigned answers taken
            with pytest.raises(gp.Refused) as ei:
                cl.seed()
            assert ei.value.nrc == "security_access_denied"
            assert "readable by group or others" in ei.value.reason
            assert "no usable key" in ei.value.reason
            info = cl.show()
            assert info["key"] is False and info["active_id"] == DEFAULT["id"]
        with GainClient(c.channel, timeout_s=10, key=gp.load_key(default_key(tmp_path))) as cl:
            with pytest.raises(gp.Refused) as ei:
                cl.upload(soft_doc)
            assert ei.value.nrc == "not_authentic"  # this controller signs nothing


def test_rollback_without_a_previous_set_is_refused(ctl):
    with GainClient(ctl.channel, key=ctl.key) as c, \
            pytest.raises(gp.Refused, match="there is no previous set"):
        c.rollback()  # the tool sees none in `show`
    # and the controller refuses a rollback request that names one anyway
    _refused(ctl, lambda c: c.routine(gp.RID_ROLLBACK, DEFAULT["id"]),
             "conditions_not_correct", "no previous set")


@pytest.mark.parametrize("which, n", [("fsync", 1), ("replace", 1), ("fsync", 2),
                                      ("fsync", 3), ("replace", 2), ("fsync", 4)])
def test_a_kill_while_persisting_leaves_a_valid_active_set(params, tmp_path, soft_doc,
                                                            which, n):
    store = GainStore(tmp_path / "state")
    store.commit(DEFAULT, "file")
    p = subprocess.run([sys.executable, "-c", KILL_AT, str(store.dir), str(n), which],
                       input=json.dumps(soft_doc), text=True)
    assert p.returncode == -9  # it was killed where asked
    g = store.load_active(make_check(params))
    assert g is not None and g.id in (DEFAULT["id"], soft_doc["id"])
    # a later commit still works over whatever the kill left
    store.commit(soft_doc, "upload")
    assert store.load_active(make_check(params)).id == soft_doc["id"]


def test_two_tools_on_one_bus_each_get_their_own_answers(ctl, soft_doc):
    """Two tools on the same bus: each takes only the answers to its requests (each sees
    the other's on 0x708 and drops them)."""
    with GainClient(ctl.channel, key=ctl.key) as a, GainClient(ctl.channel, key=ctl.key) as b:
        sa, sb = a.seed(), b.seed()
        assert sa != sb and len(sa) == len(sb) == gp.SEED_LEN
        info_a = a.show()
        assert b.show()["active_id"] == info_a["active_id"]
        assert a.ignored >= 1 and b.ignored >= 1   # each saw the other's answers
        a.upload(soft_doc)
    assert ctl.node.ctl.g.id == soft_doc["id"]


def test_stray_consecutive_frames_do_not_break_an_upload(ctl, soft_doc):
    """A foreign node sends an ISO-TP consecutive frame on 0x700 every 50 ms during the
    upload (it used to fail every upload: the receiver aborted on the wrong sequence
    number)."""
    stop = threading.Event()

    def babble():
        with open_bus(ctl.channel) as bus:
            sn = 0
            while not stop.wait(0.05):
                sn = (sn + 5) & 0xF
                bus.send(can.Message(arbitration_id=gp.GAIN_REQ,
                                     data=bytes([0x20 | sn]) + os.urandom(7),
                                     is_extended_id=False))

    t = threading.Thread(target=babble)
    t.start()
    try:
        with GainClient(ctl.channel, key=ctl.key) as c:
            out = c.upload(soft_doc)
            info = c.show()
    finally:
        stop.set()
        t.join()
    assert out["id"] == soft_doc["id"] == ctl.node.ctl.g.id
    assert info["dropped_frames"].get("stray", 0) >= 1


def default_key(tmp_path):
    p = tmp_path / "k"
    if not p.exists():
        gp.write_key(p)
    return p
