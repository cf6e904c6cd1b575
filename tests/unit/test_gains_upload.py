"""The gain service's rules without a bus (``GainService.answer`` through a
``GainSession`` whose link is the service itself): seeds, signed requests, blocks and
their CRCs, staging per tool, activation and a loop that does not take a set; the ISO-TP
guard, the transport's rate limit, the key file. Uploads to a running node over a bus are
in tests/integration/test_upload_bus.py."""

from __future__ import annotations

import json
import os
import re
import time
import uuid
import zlib
from collections import deque

import can
import isotp
import numpy as np
import pytest

from ddhcd_rt.control.gains import default_gains_path, gain_set_id
from ddhcd_rt.ops.gain_client import GainSession
from ddhcd_rt.runtime.gain_server import make_check
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire import gain_transfer as gp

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


def test_a_download_signed_with_another_key_is_refused(svc, soft_doc, tmp_path):
    other = _key(tmp_path / "other")
    tool = _session(svc, key=other)
    seed = _session(svc, client=tool.client).seed()   # the seed's answer taken on trust
    req = tool.build(DOWNLOAD, gp.announce(gp.pack_gains(soft_doc)), signed=True, seed=seed)
    pos, body = gp.open_response(req, svc.answer(req), svc.key)  # read with the right key
    assert not pos and body[0] == gp.NRC["invalid_key"]
    assert b"authentication failed: wrong key" in body
    assert svc.active().id == DEFAULT["id"]


def test_a_changed_block_is_sent_again_and_a_forged_one_refused(svc, soft_doc):
    payload = gp.pack_gains(soft_doc)
    tool = _session(svc, key=svc.key_bytes)
    tool.request(DOWNLOAD, gp.announce(payload), signed=True)
    block = payload[:gp.BLOCK_BYTES]
    changed = bytes([block[0] ^ 0x10]) + block[1:]
    req = bytearray(tool.block(1, block))
    req[-len(block)] ^= 0x10                       # changed on the way
    with pytest.raises(gp.Refused, match="arrived changed") as ei:
        tool.send(bytes(req))
    assert ei.value.nrc == "transfer_data_suspended"
    # a node without the key that makes up a block for this tool's download, with any
    # MAC it can compute (the old CRC-32 was one): refused, and nothing of it kept
    stranger = _session(svc, client=tool.client)
    for tag in (zlib.crc32(changed).to_bytes(4, "big") + bytes(gp.BLOCK_MAC_LEN - 4),
                gp.block_mac(os.urandom(32), bytes([gp.SID_TRANSFER, 1]), tool.client,
                             bytes(gp.NONCE_LEN), changed)):
        forged = stranger.build(bytes([gp.SID_TRANSFER, 1]), tag + changed)
        pos, body = gp.open_response(forged, svc.answer(forged), None)
        assert not pos and body[0] == gp.NRC["transfer_data_suspended"]
    assert svc.clients[tool.client].download.buf == b""
    for i, at in enumerate(range(0, len(payload), gp.BLOCK_BYTES)):
        tool.send(tool.block(i + 1, payload[at:at + gp.BLOCK_BYTES]))
    assert tool.send(tool.build(bytes([gp.SID_EXIT]))).decode() == soft_doc["id"]


def _redo_id(doc):
    doc = json.loads(json.dumps(doc))
    doc["id"] = gain_set_id(doc)
    return doc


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


# -- the gain-upload protocol under a second tool and a hostile bus -----------------------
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


def test_activation_activates_the_set_its_sender_staged(svc, soft_doc):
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


def test_a_foreign_seed_request_does_not_break_an_operators_write(svc, soft_doc):
    op, stranger = _session(svc, key=svc.key_bytes), _session(svc)
    announce = gp.announce(gp.pack_gains(soft_doc))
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


def test_answers_are_matched_to_their_request_and_authenticated(svc):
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


def test_malformed_requests_are_not_answered_and_logs_are_bounded(params, gains, tmp_path,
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


def test_gain_frames_beyond_a_transfers_rate_are_dropped_and_counted(params, gains,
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


def test_isotp_guard_follows_a_transfer():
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


def test_a_transfer_that_falls_behind_the_pace_is_given_up():
    """A node without the key announces a long request and sends a consecutive frame
    now and then (every 0.8 s held the receiver for 11 s): once a gap is longer than the
    pace, the next first frame (the operator's tool) begins a new transfer; a sender on
    the pace is never cut off, however long its transfer."""
    g = gp.IsoTpGuard()
    t = 0.0
    assert g.admit(bytes([0x10, 200]) + bytes(6), t)          # FF: 200 bytes
    t += gp.PACE_S * 0.9
    assert g.admit(bytes([0x21]) + bytes(7), t)               # within the pace
    assert not g.admit(bytes([0x10, 20]) + bytes(6), t)       # another FF: held back
    t += gp.PACE_S * 1.1                                      # fell behind
    assert g.admit(bytes([0x10, 20]) + bytes(6), t)           # the tool's FF begins
    for sn in range(1, 3):                                    # ... and completes
        t += 1e-3
        assert g.admit(bytes([0x20 | sn]) + bytes(7), t)
    assert g.remaining <= 0


@pytest.mark.parametrize("key", [bytes(32), b"\xab" * 32, bytes(range(4)) * 8,
                                 bytes(range(8)) * 4,          # 8 distinct, repeated
                                 bytes(range(16)) + bytes(range(16)),   # a block twice
                                 bytes(range(12)) * 2 + bytes(8)])      # 12 of 32 distinct
def test_a_low_entropy_key_is_refused(tmp_path, key):
    f = tmp_path / "k"
    f.write_text(key.hex())
    f.chmod(0o600)
    with pytest.raises(gp.KeyFileError, match="not a random key"):
        gp.load_key(f)


def test_a_drawn_key_is_taken(tmp_path):
    f = tmp_path / "k"
    gp.write_key(f)
    assert len(gp.load_key(f)) == 32


def test_a_key_that_ends_as_it_began_repeats_nothing(tmp_path):
    """A random key whose last byte is its first (1 in 256 of them) repeats no block: it
    was refused as 'a block of 31 bytes repeated' (0.46 % of drawn keys)."""
    import os

    body = os.urandom(30)
    while len(set(body)) < 24 or body[0] in body[1:]:
        body = os.urandom(30)
    key = body + bytes([body[5], body[0]])   # ends with its first byte
    f = tmp_path / "k"
    f.write_text(key.hex())
    f.chmod(0o600)
    assert gp.load_key(f) == key


def test_a_key_file_of_another_user_is_refused(tmp_path, monkeypatch):
    """The key is secret only while this user (or root) alone owns its file: one another
    user owns could be read or rewritten by them."""
    import os

    f = tmp_path / "k"
    gp.write_key(f)
    real = os.stat

    class _St:
        def __init__(self, st):
            self._st = st

        def __getattr__(self, name):
            return 4321 if name == "st_uid" else getattr(self._st, name)

    monkeypatch.setattr(gp.Path, "stat", lambda self, **kw: _St(real(self)))
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(gp.KeyFileError, match="owned by uid 4321"):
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


# -- a hostile bus: what it must not be able to take from an operator ------------------------
def test_a_first_frame_announcing_more_than_a_request_is_refused_at_once(fake_bus):
    """The controller's ISO-TP receiver takes at most the longest request (a TransferData
    block): a First Frame announcing more is answered with an overflow and counted; one
    within it is let in (clear to send)."""
    from ddhcd_rt.runtime.gain_transport import IsoTpTransport

    def first_frame(n):
        return can.Message(arbitration_id=gp.GAIN_REQ, is_extended_id=False,
                           data=bytes([0x10 | (n >> 8), n & 0xFF, 1, 2, 3, 4, 5, 6]))

    for n, flow, errors in ((gp.MAX_REQUEST_BYTES + 1, 0x32, {"transfer_too_long": 1}),
                            (gp.MAX_REQUEST_BYTES, 0x30, {})):
        t = IsoTpTransport(fake_bus(), lambda raw: None)
        t.bus.inbox.append(first_frame(n))
        t.stack.process(rx_timeout=0)
        assert [m.data[0] for m in t.bus.sent] == [flow], (n, t.bus.sent)
        assert t.transfer_errors == errors
        t.bus.shutdown()


def test_a_forged_request_under_an_operators_id_does_not_spend_its_seed(svc, soft_doc):
    op = _session(svc, key=svc.key_bytes)
    seed = op.seed()
    payload = gp.pack_gains(soft_doc)
    forger = _session(svc, key=os.urandom(32), client=op.client)   # the id, not the key
    req = forger.build(DOWNLOAD, gp.announce(payload), signed=True, seed=seed)
    pos, body = gp.open_response(req, svc.answer(req), svc.key_bytes)
    assert not pos and body[0] == gp.NRC["invalid_key"]
    op.send(op.build(DOWNLOAD, gp.announce(payload), signed=True, seed=seed))  # still good


def test_a_flood_of_seed_requests_evicts_no_operator(svc, soft_doc):
    """More seed requests under random ids than the table holds: the operator who staged
    a set and the one whose seed is older than the flood both go on."""
    staged, waiting = _session(svc, key=svc.key_bytes), _session(svc, key=svc.key_bytes)
    assert staged.write(gp.pack_gains(soft_doc)) == soft_doc["id"]
    seed = waiting.seed()
    for _ in range(10 * 16):
        _session(svc).seed()
    waiting.send(waiting.build(DOWNLOAD, gp.announce(gp.pack_gains(DEFAULT)), signed=True,
                               seed=seed))
    assert staged.routine(gp.RID_ACTIVATE, soft_doc["id"])["id"] == soft_doc["id"]
    assert svc.active().id == soft_doc["id"]


class _ForgingLink(ServiceLink):
    """A link on which another node answers each request first, in the controller's
    place (signed with a key of its own), and then (``honest``) the controller does."""

    def __init__(self, svc, honest=True):
        super().__init__(svc)
        self.honest, self.key = honest, os.urandom(32)

    def send(self, req):
        self.answers.append(gp.positive(gp.parse_request(req), b"\x00" * gp.SEED_LEN,
                                        self.key))
        if self.honest:
            super().send(req)


def test_a_forged_answer_first_does_not_end_the_tools_wait(svc):
    tool = GainSession(_ForgingLink(svc), key=svc.key_bytes, timeout_s=1.0)
    seed = tool.seed()
    assert seed != b"\x00" * gp.SEED_LEN and tool.forged == 1
    alone = GainSession(_ForgingLink(svc, honest=False), key=svc.key_bytes, timeout_s=0.2)
    with pytest.raises(gp.Refused) as ei:
        alone.send(alone.build(SEED))
    assert ei.value.nrc == "not_authentic" and alone.forged == 1


def test_an_unsigned_exit_under_an_operators_id_loses_nothing(svc, soft_doc):
    """A 37 (no MAC: anyone can send one under a tool's id, which is on the bus) before
    the payload is in leaves the download as it was; after the operator's own exit, one
    again answers the same staged set."""
    op = _session(svc, key=svc.key_bytes)
    payload = gp.pack_gains(soft_doc)
    op.request(DOWNLOAD, gp.announce(payload), signed=True)
    blocks = [payload[a:a + gp.BLOCK_BYTES] for a in range(0, len(payload), gp.BLOCK_BYTES)]
    assert len(blocks) > 1
    op.send(op.block(1, blocks[0]))
    stranger = _session(svc, client=op.client)            # the id, no key
    req = stranger.build(bytes([gp.SID_EXIT]))
    pos, body = gp.open_response(req, svc.answer(req), None)
    assert not pos and body[0] == gp.NRC["request_sequence_error"]
    for i, block in enumerate(blocks[1:], start=2):       # the operator goes on
        op.send(op.block(i, block))
    assert op.send(op.build(bytes([gp.SID_EXIT]))).decode() == soft_doc["id"]
    req = stranger.build(bytes([gp.SID_EXIT]))
    pos, body = gp.open_response(req, svc.answer(req), None)
    assert pos and body.decode() == soft_doc["id"]        # the same exit: nothing new
    assert svc.clients[op.client].staged.id == soft_doc["id"]


# -- the chamber retest routine (ddhcd chambers retest) ------------------------------------
def test_a_signed_retest_makes_the_monitor_probe_its_failed_chambers(svc, params, gains):
    """31 01 FF 02: signed, it asks the chamber health monitor for a probe of the failed
    chambers it names at the next sample; the probe then lets that chamber stroke once."""
    from ddhcd_rt.control.guard import ChamberGuard
    from ddhcd_rt.control.health import Failure
    from ddhcd_rt.control.law import Sample

    ctl = make_controller(params, gains, None)
    guard = ChamberGuard(ctl, params, probe_revs=50)
    svc.retest = guard.retest
    tool = _session(svc, key=svc.key_bytes)
    assert tool.retest() == {"probing": []}          # nothing failed: nothing to probe
    # piston 3 declared failed and isolated, as the monitor does it
    guard.health.failed[0, 3] = True
    guard.health.events.append(Failure(0, 3, 100, 0.2, "delivers 0.01", 2))
    ctl.isolate(0, 3)
    guard._next_probe[(0, 3)] = 10 ** 9               # its periodic probe far off
    assert tool.retest(1) == {"probing": []}          # the rod bank has none
    out = tool.retest(0, 3)
    assert [(e["bank"], e["index"]) for e in out["probing"]] == [("piston", 3)]
    assert svc.accepted == 3
    ctl.reset(Sample(0, 58e5, 45e5, 0.1))
    guard.after_step(200, 58e5, 45e5, 0.1, (0, 0))
    assert ctl.probe_until[0][3] == 200 + guard.n + 1   # the probe: its next revolution
    # unsigned, or with a bank that is not one, nothing happens
    unsigned = _session(svc, key=None)
    head = bytes([gp.SID_ROUTINE, 0x01]) + gp.RID_RETEST.to_bytes(2, "big")
    with pytest.raises(gp.Refused) as ei:
        unsigned.request(head, bytes([0, 3]))
    assert ei.value.nrc == "incorrect_length"
    with pytest.raises(gp.Refused, match="bank 7") as ei:
        tool.request(head, bytes([7, 3]), signed=True)
    assert ei.value.nrc == "request_out_of_range" and svc.accepted == 3


def test_a_retest_without_a_monitor_says_so(svc):
    tool = _session(svc, key=svc.key_bytes)
    with pytest.raises(gp.Refused, match="no chamber health monitor") as ei:
        tool.retest()
    assert ei.value.nrc == "conditions_not_correct"
