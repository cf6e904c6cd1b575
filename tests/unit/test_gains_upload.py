"""Gain upload over CAN (ISO-TP, UDS-style services, HMAC with a one-time seed): each
class of bad upload is refused with its reason and the running set stays; a good one is
persisted, swapped without a bump, shown, rolled back; the store survives a kill."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import threading
import time
import uuid
from collections import deque

import can
import isotp
import numpy as np
import pytest

from ddhcd_rt.config.params import load_params
from ddhcd_rt.control.gains import default_gains_path, gain_set_id
from ddhcd_rt.ops.gain_client import GainClient, GainSession
from ddhcd_rt.ops.simulate import make_controller
from ddhcd_rt.runtime.gain_server import gain_service, make_check
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire import gain_transfer as gp
from ddhcd_rt.wire.bus import open_bus

DEFAULT = json.loads(default_gains_path().read_text())


def _key(path):
    gp.write_key(path)
    return gp.load_key(path)


DOWNLOAD = bytes([gp.SID_DOWNLOAD])
ACTIVATE = bytes([gp.SID_ROUTINE, 0x01]) + gp.RID_ACTIVATE.to_bytes(2, "big")
SEED = bytes([gp.SID_SECURITY, 0x01])


class ServiceLink:
    """The gain service itself as a session's link (no bus): each request answered at
    once, the answer queued for ``recv``."""

    def __init__(self, svc):
        self.svc, self.answers = svc, deque()

    def send(self, req):
        resp = self.svc.answer(req)
        if resp is not None:
            self.answers.append(resp)

    def recv(self, timeout_s):
        return self.answers.popleft() if self.answers else None


def _session(svc, key=None, client=None):
    return GainSession(ServiceLink(svc), key=key, timeout_s=1.0, client=client)


def _announce(payload):
    """The body of a RequestDownload of ``payload``: its size and SHA-256."""
    return len(payload).to_bytes(4, "big") + hashlib.sha256(payload).digest()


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
    # a download signed with another key is refused by the controller
    svc = ctl.service.service
    tool = _session(svc, key=other)
    seed = _session(svc, client=tool.client).seed()   # the seed's answer taken on trust
    req = tool.build(DOWNLOAD, _announce(gp.pack_gains(soft_doc)), signed=True, seed=seed)
    pos, body = gp.open_response(req, svc.answer(req), svc.key)  # read with the right key
    assert not pos and body[0] == gp.NRC["invalid_key"]
    assert b"authentication failed: wrong key" in body
    assert ctl.node.ctl.g.id == DEFAULT["id"]


def test_tampered_payload_is_refused(ctl, soft_doc):
    def tampered(c):
        req = bytearray(c.build(DOWNLOAD, _announce(gp.pack_gains(soft_doc)), signed=True))
        req[-5] ^= 0x01  # one bit of the announced SHA-256 changed on the way
        c.send(bytes(req))

    _refused(ctl, tampered, "invalid_key", "request was changed")


def test_a_changed_block_is_sent_again_and_a_forged_one_refused(ctl, soft_doc):
    payload = gp.pack_gains(soft_doc)
    tool = _session(ctl.service.service, key=ctl.key)
    tool.request(DOWNLOAD, _announce(payload), signed=True)
    block = payload[:gp.BLOCK_BYTES]
    changed = bytes([block[0] ^ 0x10]) + block[1:]
    with pytest.raises(gp.Refused, match="arrived changed") as ei:
        tool.request(bytes([gp.SID_TRANSFER, 1]), gp.crc32(block) + changed)
    assert ei.value.nrc == "transfer_data_suspended"
    # an attacker who recomputes the CRC: the block is kept, but the exit checks the
    # payload against the SHA-256 of the authenticated download request
    tool.request(bytes([gp.SID_TRANSFER, 1]), gp.crc32(changed) + changed)
    for i, at in enumerate(range(gp.BLOCK_BYTES, len(payload), gp.BLOCK_BYTES)):
        b = payload[at:at + gp.BLOCK_BYTES]
        tool.request(bytes([gp.SID_TRANSFER, i + 2]), gp.crc32(b) + b)
    with pytest.raises(gp.Refused, match=r"not the one announced \(SHA-256\)"):
        tool.request(bytes([gp.SID_EXIT]))
    assert ctl.node.ctl.g.id == DEFAULT["id"]


def test_replayed_upload_is_refused(ctl, soft_doc):
    def replay(c):
        req = c.build(DOWNLOAD, _announce(gp.pack_gains(soft_doc)), signed=True)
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


def default_key(tmp_path):
    p = tmp_path / "k"
    if not p.exists():
        gp.write_key(p)
    return p


def test_rollback_without_a_previous_set_is_refused(ctl):
    with GainClient(ctl.channel, key=ctl.key) as c, \
            pytest.raises(gp.Refused, match="there is no previous set"):
        c.rollback()  # the tool sees none in `show`
    # and the controller refuses a rollback request that names one anyway
    _refused(ctl, lambda c: c.routine(gp.RID_ROLLBACK, DEFAULT["id"]),
             "conditions_not_correct", "no previous set")


def test_adopt_is_bumpless(params, gains, soft_doc):
    """Swapping gains mid-run leaves the fractions at the swap state unchanged."""
    from ddhcd_rt.control.gains import validate
    from ddhcd_rt.control.law import Sample

    g0 = gains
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


def test_isotp_address_is_the_dbc_pair():
    a, b = gp.controller_address(), gp.tool_address()
    assert a.get_tx_arbitration_id(isotp.TargetAddressType.Physical) == 0x708
    assert b.get_tx_arbitration_id(isotp.TargetAddressType.Physical) == 0x700




class _StalledLoop(GainSwaps):
    """A loop that never reaches its next sample boundary: every request is withdrawn."""

    def request(self, gains, source, timeout_s=5.0):
        return super().request(gains, source, timeout_s=0.0)


def test_activation_the_loop_does_not_take_is_refused(params, gains, tmp_path, soft_doc):
    """A loop that does not reach a sample boundary in time (stalled): the activation is
    answered with a refusal, and the running set is reported as still active."""
    from ddhcd_rt.runtime.gain_service import GainService

    g0 = gains
    key = _key(tmp_path / "key")
    svc = GainService(key=key, key_problem="", store=GainStore(tmp_path / "s"),
                      check=make_check(params, g0), swaps=_StalledLoop(),
                      active=lambda: g0, source="file")
    tool = _session(svc, key=key)
    assert tool.write(gp.pack_gains(soft_doc)) == soft_doc["id"]
    with pytest.raises(gp.Refused, match=f"{g0.id} stays active") as ei:
        tool.request(ACTIVATE, soft_doc["id"].encode(), signed=True)
    assert ei.value.nrc == "conditions_not_correct"
    assert svc.info()["active_id"] == g0.id and svc.accepted == 0


def test_a_swap_the_loop_never_takes_is_withdrawn(params, gains, soft_doc):
    from ddhcd_rt.control.gains import validate

    g0 = gains
    g1 = validate(soft_doc, params.fingerprint(), params.ddm.sample_period_s)
    with can.Bus(interface="virtual", channel=f"swap-{uuid.uuid4().hex[:6]}") as bus:
        node = ControllerNode(make_controller(params, g0, None), bus, hil=params.hil,
                              sample_period_s=0.002)  # its loop is not running
        assert node.swaps.request(g1, "upload", timeout_s=0.05) == -1
        assert not node.swaps.pending and node.ctl.g.id == g0.id
        node._apply_swap(7)  # a loop iteration after the withdrawal changes nothing
        assert node.ctl.g.id == g0.id and node.swaps.switches == []


# -- issue 11, item 3: the gain-upload protocol under a second tool and a hostile bus -------
@pytest.fixture
def svc(params, gains, tmp_path, adopting_loop):
    """A gain service on its own (no loop): swaps are recorded, the loop takes each."""
    from ddhcd_rt.runtime.gain_service import GainService

    g0 = gains
    key = _key(tmp_path / "key")
    active = [g0]
    s = GainService(key=key, key_problem="", store=GainStore(tmp_path / "s"),
                    check=make_check(params, g0),
                    swaps=adopting_loop(100, on_adopt=lambda g: active.__setitem__(0, g)),
                    active=lambda: active[0], source="file")
    s.key_bytes = key
    return s


def test_item3_activation_activates_the_set_its_sender_staged(svc, soft_doc):
    """Operator 1 stages A, operator 2 stages B, operator 1 activates: A is live (the MAC
    binds the id of the set it activates; staging is per tool)."""
    op1, op2 = _session(svc, key=svc.key_bytes), _session(svc, key=svc.key_bytes)
    a, b = DEFAULT, soft_doc
    assert op1.write(gp.pack_gains(a)) == a["id"]
    assert op2.write(gp.pack_gains(b)) == b["id"]
    assert op1.routine(gp.RID_ACTIVATE, a["id"])["id"] == a["id"]
    assert svc.active().id == a["id"]
    # an activation naming a set the sender did not stage is refused, nothing changes
    with pytest.raises(gp.Refused, match="nothing staged"):
        op1.routine(gp.RID_ACTIVATE, b["id"])
    with pytest.raises(gp.Refused, match=re.escape(
            f"is not the one this tool staged ({b['id']})")):
        op2.routine(gp.RID_ACTIVATE, a["id"])
    assert svc.active().id == a["id"]
    assert op2.routine(gp.RID_ACTIVATE, b["id"])["id"] == b["id"]
    assert svc.active().id == b["id"]


def test_item3_a_foreign_seed_request_does_not_break_an_operators_write(svc, soft_doc):
    op, stranger = _session(svc, key=svc.key_bytes), _session(svc)
    announce = _announce(gp.pack_gains(soft_doc))
    seed = op.seed()
    assert len(stranger.seed()) == gp.SEED_LEN  # any node may ask for a seed: its own
    op.send(op.build(DOWNLOAD, announce, signed=True, seed=seed))  # still good
    # a seed request that does use the operator's client id says what happened
    seed = op.seed()
    _session(svc, client=op.client).seed()
    with pytest.raises(gp.Refused, match="replaced by a later seed request with the same "
                                         "client id") as ei:
        op.send(op.build(DOWNLOAD, announce, signed=True, seed=seed))
    assert ei.value.nrc == "request_sequence_error"


def test_item3_answers_are_matched_to_their_request_and_authenticated(svc):
    tool = _session(svc, key=svc.key_bytes)
    req = tool.build(SEED)
    resp = svc.answer(req)
    assert gp.open_response(req, resp, svc.key_bytes)[0]
    # another request's answer (another tool, or this tool's earlier request) is not taken
    assert gp.open_response(tool.build(SEED), resp, svc.key_bytes) is None
    assert gp.open_response(_session(svc).build(SEED), resp, svc.key_bytes) is None
    # a session on a link that also carries another tool's answers takes only its own
    other = _session(svc, key=svc.key_bytes)
    other.link.answers.append(resp)
    assert len(other.seed()) == gp.SEED_LEN and other.ignored == 1
    # a node without the key answering in the controller's place: not authentic
    r = gp.parse_request(req)
    forged = gp.positive(r, b"\x00" * gp.SEED_LEN, None)
    with pytest.raises(gp.Refused, match="not signed"):
        gp.open_response(req, forged, svc.key_bytes)
    forged = gp.positive(r, b"\x00" * gp.SEED_LEN, os.urandom(32))
    with pytest.raises(gp.Refused, match="does not match this key"):
        gp.open_response(req, forged, svc.key_bytes)
    bad = bytearray(resp)
    bad[-40] ^= 1  # the seed changed on the way
    with pytest.raises(gp.Refused, match="does not match this key"):
        gp.open_response(req, bytes(bad), svc.key_bytes)


def test_item3_two_tools_on_one_bus_each_get_their_own_answers(ctl, soft_doc):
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


def test_item3_malformed_requests_are_not_answered_and_logs_are_bounded(params, gains, tmp_path,
                                                                         caplog, adopting_loop):
    from ddhcd_rt.runtime.gain_service import GainService

    g0 = gains
    s = GainService(key=_key(tmp_path / "key"), key_problem="", store=None,
                    check=make_check(params, g0), swaps=adopting_loop(),
                    active=lambda: g0, source="file")
    caplog.set_level("INFO", logger="ddhcd_rt.runtime.gain_service")
    rng = np.random.default_rng(3)
    for _ in range(5000):
        assert s.answer(bytes(rng.integers(0, 256, rng.integers(0, 16)))) is None \
            or True
    answered = sum(s.refused.values())
    assert s.malformed + answered == 5000 and s.malformed > 4000
    lines = [r for r in caplog.records if r.name == "ddhcd_rt.runtime.gain_service"]
    assert len(lines) <= 10, lines  # one line per kind of event per 10 s


def test_item3_gain_frames_beyond_a_transfers_rate_are_dropped_and_counted(params, gains,
                                                                           adopting_loop):
    from ddhcd_rt.runtime.gain_server import GainServer
    from ddhcd_rt.runtime.gain_transport import RATE_BURST

    # a flow-control frame: the guard passes it
    m = can.Message(arbitration_id=gp.GAIN_REQ, data=bytes([0x30, 0, 0, 0, 0, 0, 0, 0]),
                    is_extended_id=False)

    def flood(n: int, read_pause_s: float) -> tuple[int, int, float]:
        """n frames queued for a service, then read with a pause after each frame it
        hands on: (handed on, dropped for the rate, s the frames took to send)."""
        channel = f"flood-{uuid.uuid4().hex[:6]}"
        with can.Bus(interface="virtual", channel=channel) as mine, \
                can.Bus(interface="virtual", channel=channel) as other:
            s = GainServer(mine, key=None, key_problem="none", store=None,
                           check=make_check(params, gains), swaps=adopting_loop(),
                           active=lambda: gains, source="file")
            t0 = time.monotonic()
            for _ in range(n):
                other.send(m)
            sent_in = time.monotonic() - t0
            handed_on = 0
            while s.transport._rx(0.0) is not None:
                handed_on += 1
                if read_pause_s:
                    time.sleep(read_pause_s)   # the slow reader (not a synchronisation)
        return handed_on, s.transport.dropped["rate"], sent_in

    handed_on, dropped, sent_in = flood(10_000, 0.0)
    assert handed_on + dropped == 10_000
    # the rate a transfer can have, by the frames' arrival: however slowly this process
    # then reads the backlog (a slow day's reader refilled the bucket as it read)
    assert handed_on <= RATE_BURST + 2000 * sent_in + 1
    # a reader slower than the rate (one frame a ms, as a loaded machine reads a queued
    # flood) still hands on no more than the frames' arrival allows
    slow, _, sent_in = flood(1000, 1e-3)
    assert slow <= RATE_BURST + 2000 * sent_in + 1, (slow, sent_in)


def test_item3_stray_consecutive_frames_do_not_break_an_upload(ctl, soft_doc):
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


def test_item3_isotp_guard_follows_a_transfer():
    g = gp.IsoTpGuard()
    assert g.admit(bytes([0x10, 20]) + bytes(6), 0.0)        # FF of 20 bytes: 6 in it
    assert not g.admit(bytes([0x22]) + bytes(7), 0.0)        # SN 2 before 1: dropped
    assert not g.admit(bytes([0x02, 1, 2]), 0.0)             # a SF inside a transfer
    assert g.admit(bytes([0x21]) + bytes(7), 0.0)            # 13 bytes
    assert g.admit(bytes([0x30, 0, 0]), 0.0)                 # flow control passes
    assert g.admit(bytes([0x22]) + bytes(7), 0.0)            # 20: complete
    assert not g.admit(bytes([0x23]) + bytes(7), 0.0)        # no transfer: a stray CF
    assert g.admit(bytes([0x02, 1, 2]), 0.0) and g.dropped == 3
    assert g.admit(bytes([0x10, 0, 0, 0, 0x10, 0]) + bytes(2), 1.0)  # 32-bit length
    assert g.admit(bytes([0x02, 1, 2]), 3.0)                 # stale transfer: given up


@pytest.mark.parametrize("key", [bytes(32), b"\xab" * 32, bytes(range(4)) * 8])
def test_item3_a_low_entropy_key_is_refused(tmp_path, key):
    f = tmp_path / "k"
    f.write_text(key.hex())
    f.chmod(0o600)
    with pytest.raises(gp.KeyFileError, match="not a random key"):
        gp.load_key(f)


@pytest.mark.parametrize("key", ["mass_kg", "area_piston_m2", "lead_s", "load_force_n"])
def test_a_servo_set_with_a_feedforward_not_of_this_drive_is_refused(params, key):
    """The feedforward is open loop: a wrong mass, area, lead or load in it leaves every
    stability check passing and only the tracking wrong, so the check compares it with
    the one this controller's parameters give."""
    from ddhcd_rt.control.gains import GainError

    check = make_check(params)
    assert check(json.dumps(DEFAULT).encode()).id == DEFAULT["id"]
    doc = json.loads(json.dumps(DEFAULT))
    doc["feedforward"][key] = doc["feedforward"][key] * 1.02 + 1.0  # 0 N load: 1 N
    with pytest.raises(GainError, match=f"feedforward.{key} differs"):
        check(json.dumps(_redo_id(doc)).encode())
    no_coulomb = json.loads(json.dumps(DEFAULT))
    no_coulomb["feedforward"]["coulomb_n"] = 0.0  # designed without it: a choice, taken
    assert check(json.dumps(_redo_id(no_coulomb)).encode()).feedforward["coulomb_n"] == 0.0
