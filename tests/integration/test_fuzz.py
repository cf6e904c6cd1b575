"""Fuzzing (hypothesis): every decoder of the DBC, the E2E receiver, both nodes' frame
handling and the gain-transfer receiver take random ids, DLCs and payloads without an
exception; every frame is either decoded and valid or rejected and counted.

Each example is a batch of frames; each test counts the frames it put through and
asserts its share (``PER_EXAMPLE``: the six together put over 100 000 random frames
through), and the decoder test that every id of the DBC got its share.
"""

from __future__ import annotations

import math
import os
import random
from collections import Counter

import can
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ddhcd_rt.control.law import Controller
from ddhcd_rt.runtime.gain_server import GainServer, make_check
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.wire import gain_transfer as gp
from ddhcd_rt.wire import protocol as P
from plant_emulator.rig import RigNode

CODEC = P.Codec()
IDS = sorted(m.frame_id for m in CODEC.db.messages)
KEY = bytes(range(32))  # the service's key: its answers are checked with it
# seeded in the host tier (the same inputs every run); DDHCD_FUZZ_EXAMPLES=N makes a
# longer, randomised run of every fuzzer: `DDHCD_FUZZ_EXAMPLES=5000 pytest -m fuzz`
RANDOM = os.environ.get("DDHCD_FUZZ_EXAMPLES") is not None
FUZZ = settings(max_examples=int(os.environ.get("DDHCD_FUZZ_EXAMPLES", "200")), deadline=None,
                derandomize=not RANDOM,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
pytestmark = [pytest.mark.fuzz, pytest.mark.offline]
#: frames (requests) each example of a fuzzer puts through at least, on average: a
#: batch is 50-150 frames (20-60 requests)
PER_EXAMPLE = 80
DECODE_EXAMPLES = 400


def _fix_crc(fid: int, data: bytes) -> bytes:
    """Give an E2E frame a CRC that fits its counter, so the decoder behind it is reached."""
    if fid not in CODEC.e2e_ids or len(data) != CODEC.message(fid).length:
        return data
    b = bytearray(data)
    b[0] = compute_profile2_crc(bytes(b), P.data_id(fid, b[1] & 0xF))
    return bytes(b)


def random_frame(rnd: random.Random) -> can.Message:
    """A random frame: mostly ids of the DBC (else any 11/29-bit id), any DLC 0-8, any
    payload (one in eight all zeros or all ones: the signals' edges), half of them with a
    valid E2E CRC; now and then an error or remote frame."""
    ext = rnd.random() < 0.5 if rnd.randint(0, 9) == 0 else False
    fid = rnd.randint(0, 0x1FFFFFFF if ext else 0x7FF) if rnd.randint(0, 4) == 0 \
        else rnd.choice(IDS)
    n = rnd.randint(0, 8)
    edge = rnd.randint(0, 15)
    data = bytes([0x00] * n) if edge == 0 else bytes([0xFF] * n) if edge == 1 \
        else rnd.randbytes(n)
    if rnd.random() < 0.5:
        data = _fix_crc(fid, data)
    kind = rnd.randint(0, 30)
    return can.Message(arbitration_id=fid, data=data, dlc=len(data), is_extended_id=ext,
                       is_error_frame=kind == 0, is_remote_frame=kind == 1,
                       timestamp=0.0)


def _batch(seed: int, none_share: float = 0.0) -> list[can.Message | None]:
    """50-150 random frames from ``seed``; with ``none_share``, that share of them
    ``None`` (where a genuine sample goes)."""
    rnd = random.Random(seed)
    return [None if rnd.random() < none_share else random_frame(rnd)
            for _ in range(rnd.randint(50, 150))]


#: a batch of frames drawn from one seed that hypothesis draws (and reports on a
#: failure): one draw per example, where a draw per field of every frame spent most of
#: the fuzzers' time in hypothesis itself; the same distribution of frames
SEEDS = st.integers(0, 2**63 - 1)
batches = SEEDS.map(_batch)


def _in_range(fid: int, signals: dict) -> bool:
    for s in CODEC.message(fid).signals:
        if s.name in signals and s.minimum is not None and s.maximum is not None:
            v = signals[s.name]
            if not (math.isfinite(v) and s.minimum - 1e-9 <= v <= s.maximum + 1e-9):
                return False
    return True


def test_every_decoder_decodes_valid_or_rejects_with_a_class():
    per_id: Counter[int] = Counter()
    n = DECODE_EXAMPLES if not RANDOM else FUZZ.max_examples
    settings(FUZZ, max_examples=n)(given(frames=batches)(_decode))(per_id)
    assert sum(per_id.values()) >= PER_EXAMPLE * n, per_id
    # every id of the DBC met often enough to reach its decoder
    assert all(per_id[i] >= 5 * n for i in IDS), {hex(i): per_id[i] for i in IDS}


def _decode(per_id, frames):
    for m in frames:
        per_id[m.arbitration_id] += 1
        try:
            d = CODEC.decode(m)
        except P.FrameError as exc:
            assert exc.kind in P.REJECT_CLASSES
            continue
        # decoded: a data frame of the DBC with its length, a right CRC, values in range
        assert not (m.is_error_frame or m.is_remote_frame or m.is_extended_id)
        assert len(m.data) == CODEC.message(m.arbitration_id).length
        assert _in_range(m.arbitration_id, d.signals)
        if m.arbitration_id in CODEC.e2e_ids:
            assert m.data[0] == compute_profile2_crc(bytes(m.data),
                                                     P.data_id(m.arbitration_id, d.counter))


def _run(fuzzer, *args, share: float = 1.0) -> int:
    """Every example of ``fuzzer`` (a function of a counter, ``args`` and then the drawn
    values, which counts what it put through in the counter's ``n``), asserting that
    they put ``share`` of PER_EXAMPLE through per example; the count."""
    seen: Counter[str] = Counter()
    FUZZ(fuzzer)(seen, *args)
    assert seen["n"] >= PER_EXAMPLE * FUZZ.max_examples * share, (fuzzer, seen)
    return seen["n"]


def test_e2e_receiver_counts_every_frame():
    _run(_e2e)


@given(frames=batches, accept=st.sampled_from([P.RIG_TO_CTRL, P.CTRL_TO_RIG]))
def _e2e(seen, frames, accept):
    rx = P.E2EReceiver(CODEC, accept)
    for m in frames:
        seen["n"] += 1
        rx.accept(m)
    assert rx.accepted + rx.total_rejected + rx.ignored == len(frames)
    assert set(rx.rejected) <= set(P.REJECT_CLASSES)




def _stream(k: int, counters: P.AliveCounters) -> list[can.Message]:
    """The three frames of a genuine sample k."""
    return [CODEC.shaft(k, 0.1 * k, 157.0, counters.next(P.SHAFT)),
            CODEC.pressure(k, 47e5, 40e5, counters.next(P.PRESSURE)),
            CODEC.position(k, 0.1, counters.next(P.POSITION))]


def test_controller_node_takes_any_frames_and_only_decides_on_genuine_samples(
        params, gains, fake_bus):
    """Random frames between the genuine samples (``None`` marks where a genuine sample
    goes): no exception; each frame is accepted, rejected and counted, ignored, or an
    error frame; every command sent is idle or a decision on a complete sample."""
    # the law's reference is fitted once (make_controller checks it asks no more than the
    # banks deliver: most of a node's construction); each example gets a fresh law on it
    law = make_controller(params, gains, None)
    _run(_controller, params, gains, fake_bus, law.ref)


@given(items=SEEDS.map(lambda seed: _batch(seed, none_share=0.5)))
def _controller(seen, params, gains, fake_bus, ref, items):
    """Random frames between the genuine samples (``None`` marks where a genuine sample
    goes): no exception; each frame is accepted, rejected and counted, ignored, or an
    error frame; every command sent is idle or a decision on a complete sample."""
    law = Controller(gains, params.ddm.chambers_per_bank, ref,
                     params.control.rod_pressure_reference_pa, params.ddm.sample_period_s)
    node = ControllerNode(law, fake_bus(), hil=params.hil,
                          sample_period_s=params.ddm.sample_period_s, timeout_samples=1e9,
                          codec=CODEC)
    c = P.AliveCounters()
    k, n, errors, gain_frames = 0, 0, 0, 0
    for it in items:
        batch = _stream(k, c) if it is None else [it]
        k += it is None
        for m in batch:
            n += 1
            errors += m.is_error_frame
            gain_frames += (m.arbitration_id == P.GAIN_REQ and not m.is_extended_id
                            and not m.is_error_frame)
            node.on_frame(m)
    seen["n"] += n
    rx = node.rx
    assert node.error_frames == errors
    # each frame exactly once: accepted, rejected, ignored (a gain request among them: the
    # gain service reads those on its own socket), or an error frame
    assert (rx.accepted + rx.total_rejected - rx.rejected_later + rx.ignored + errors) == n
    assert rx.ignored >= gain_frames
    for m in node.bus.sent:
        d = CODEC.decode(m)  # every frame it sent is valid
        if d.frame_id == P.VALVE_CMD and any(
                d.signals[f"Mode{b}{j}"] for b in ("Piston", "Rod")
                for j in range(int(d.signals["PlanLength"]))):
            # a pump or motor command only follows a genuine sample (k - 1 decided on)
            assert 0 <= d.signals["Sample"] - 1 < k
    node.bus.shutdown()


def test_rig_takes_any_frames_and_applies_only_valid_commands(params, fake_bus):
    _run(_rig, params, fake_bus)


@given(frames=batches)
def _rig(seen, params, fake_bus, frames):
    rig = RigNode(params, fake_bus(), realtime=False, duration_s=0.01)
    for i, m in enumerate(frames):
        seen["n"] += 1
        rig._on_frame(m, k_next=i // 10)
        if i % 10 == 9:
            rig._latch(i // 10)
    rig.bus.shutdown()
    rx = rig.rx
    # each frame once: accepted, rejected, or ignored; a command accepted and then found
    # stale (for a sample already latched) is rejected later too, and counted so
    assert rx.accepted + rx.total_rejected - rx.rejected_later + rx.ignored == len(frames)
    s = rig.stats
    assert s.commands_ok + s.bad <= rx.accepted  # applied or refused: only accepted frames


@pytest.fixture(scope="module")
def service(params, gains, fake_bus, adopting_loop):
    svc = GainServer(fake_bus(), key=KEY, key_problem="", store=None,
                     check=make_check(params, gains), swaps=adopting_loop(),
                     active=lambda: gains, source="test", rate_frames_s=1e12)
    yield svc
    svc.transport.bus.shutdown()


gain_frames = st.lists(st.binary(min_size=0, max_size=8).map(
    lambda d: can.Message(arbitration_id=P.GAIN_REQ, data=d, dlc=len(d),
                          is_extended_id=False)), min_size=50, max_size=150)


def test_gain_transfer_receiver_takes_any_frames(service):
    """Random ISO-TP frames into the service's own transport stack, each completed
    request into its handler: no exception, every answer a well-formed response, and no
    random request ever stages or activates a gain set."""
    _run(_gain_transfer, service)


@given(frames=gain_frames)
def _gain_transfer(seen, service, frames):
    for m in frames:
        seen["n"] += 1
        service.transport.bus.inbox.append(m)
        service.transport.stack.process(rx_timeout=0)
        while (req := service.transport.stack.recv()) is not None:
            resp = service.service.answer(bytes(req))
            _well_formed(bytes(req), resp)
    assert service.service.swaps.switches == [] and not _staged(service)


def _staged(service):
    return [c.staged for c in service.service.clients.values() if c.staged is not None]


def _well_formed(req: bytes, resp: bytes | None) -> None:
    """No answer to a request too short to name its tool; else an answer that echoes the
    tool and the nonce, positive or negative, and carries the controller's MAC."""
    r = gp.parse_request(req)
    if r is None:
        assert resp is None
        return
    assert isinstance(resp, bytes) and resp[0] in (gp.NEGATIVE, req[0] + 0x40)
    ok = gp.open_response(req, resp, KEY)
    assert ok is not None


def test_gain_service_handler_refuses_random_requests(service):
    _run(_gain_requests, service, share=0.35)   # 20-60 requests an example


@given(reqs=st.lists(st.tuples(st.sampled_from([gp.SID_SECURITY, gp.SID_READ,
                                                gp.SID_DOWNLOAD, gp.SID_TRANSFER,
                                                gp.SID_EXIT, gp.SID_ROUTINE, 0x10, 0x3E]),
                               st.binary(max_size=64)), min_size=20, max_size=60))
def _gain_requests(seen, service, reqs):
    for sid, tail in reqs:
        seen["n"] += 1
        req = bytes([sid]) + tail
        resp = service.service.answer(req)
        _well_formed(req, resp)
        if resp is not None and sid in (gp.SID_DOWNLOAD, gp.SID_EXIT, gp.SID_ROUTINE):
            assert resp[0] == gp.NEGATIVE  # no MAC over a fresh seed: never accepted
    assert service.service.swaps.switches == [] and not _staged(service)
