"""The controller's side of the gain transfer: an ISO-TP server (can-isotp) that runs in
its own thread beside the control loop.

Its frames: on SocketCAN and udp_multicast a socket of its own whose kernel filter passes
GAIN_REQ only (a flood on that id never reaches the loop's socket; ``wire.bus``); on a bus
without kernel filters (virtual) every socket receives every frame, so a second one would
only double the work and wake this thread for each frame of the loop: there the loop
hands the GAIN_REQ frames it receives to ``feed`` (rate-limited, never waiting) and
answers go out on the loop's bus. A
write is checked here, off the loop: the MAC, the payload, then every check of
``gains.validate`` and ``gains.check_model`` (schema, version, shapes, finite numbers,
fingerprint, the closed loop with the controller's own design model stable). Activation
persists the set first (atomic, the old one kept as previous), then asks the loop to swap
at its next sample boundary (``ControllerNode.request_swap``) and answers with the sample
from which the new set decides. Every refusal is answered with its reason and counted.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import math
import os
import queue
import sys
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import Any

import can
import isotp

from ddhcd_rt.control.gains import GainError, GainSet
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.wire import gain_transfer as gp
from ddhcd_rt.wire.bus import (
    MalformedFrame,
    filters_in_kernel,
    open_bus,
    received_at,
    send_before,
)

log = logging.getLogger(__name__)

SEED_LIFETIME_S = 30.0
MAX_CLIENTS = 16            # tools with a seed or a staged set at one time (oldest dropped)
RATE_FRAMES_S = 2000.0      # GAIN_REQ frames/s the loop hands on (ISO-TP at STmin 1 ms
RATE_BURST = 64             #  sends <= 1000/s); a flood beyond is dropped and counted
LOG_EVERY_S = 10.0          # per kind of event, one log line per this many seconds
INBOX = 256                 # GAIN_REQ frames the loop may have handed on, not yet read

# can-isotp logs every protocol error as a warning: a flood of stray frames would write
# thousands of lines (journald then drops the state-change lines too). They are counted
# here (transfer_errors) and logged at the rate above.
logging.getLogger("isotp").setLevel(logging.CRITICAL)


class RateLimitedLog:
    """At most one line per kind of event every ``every_s`` (warnings of this module's
    logger); the lines held back are counted and said with the next one of that kind."""

    def __init__(self, every_s: float = LOG_EVERY_S) -> None:
        self.every = every_s
        self._last: dict[str, float] = {}
        self.suppressed: Counter[str] = Counter()

    def __call__(self, kind: str, line: str) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) < self.every:
            self.suppressed[kind] += 1
            return
        self._last[kind] = now
        held = self.suppressed.pop(kind, 0)
        log.warning("%s%s", line, f" ({held} more like it in the last {self.every:g} s)"
                    if held else "")


class TokenBucket:
    """``take(at)`` is True while the rate is kept (``rate`` per s, bursts of ``burst``),
    by the frames' arrival times ``at`` (monotonic s; default now): frames that came
    faster than a transfer can send them are a flood however late this thread reads
    them (a reader the machine slowed would otherwise refill the bucket as it reads a
    backlog, and hand a flood on at the pace it reads)."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens, self.t = burst, time.monotonic()

    def take(self, at: float | None = None) -> bool:
        now = time.monotonic() if at is None else at
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self.t) * self.rate)
        self.t = max(self.t, now)
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class _Download:
    """A payload coming in blocks: announced size and SHA-256, what came so far."""

    __slots__ = ("size", "digest", "buf", "seq", "last_crc", "t")

    def __init__(self, size: int, digest: bytes) -> None:
        self.size, self.digest = size, digest
        self.buf = bytearray()
        self.seq = 1              # the next block's sequence counter (UDS: from 1)
        self.last_crc = b""
        self.t = time.monotonic()


class _Client:
    """What the server keeps for one tool (by its client id): its seeds, a download in
    progress and its staged set."""

    __slots__ = ("seed", "seed_t", "replaced", "download", "staged", "t")

    def __init__(self) -> None:
        self.seed: bytes | None = None
        self.seed_t = 0.0
        self.replaced: bytes | None = None   # the seed a later seed request replaced
        self.download: _Download | None = None
        self.staged: GainSet | None = None
        self.t = time.monotonic()


class GainServer:
    def __init__(self, bus: can.BusABC, *, key: bytes | None, key_problem: str,
                 store: GainStore | None, check: Callable[[bytes], GainSet],
                 swap: Callable[[GainSet, str], int], active: Callable[[], GainSet],
                 source: str, switches: list[dict[str, Any]] | None = None,
                 rate_frames_s: float = RATE_FRAMES_S, own_bus: bool = False,
                 shared: bool = False) -> None:
        self.bus = bus              # the service's own socket: GAIN_REQ in, GAIN_RESP out
        self.own_bus = own_bus      # opened for it (attach): shut down with it
        # shared: no socket of its own; the loop feeds the GAIN_REQ frames it receives,
        # answers go out on the loop's bus (given to ``start``)
        self.shared = shared
        self._inbox: queue.Queue[can.Message] = queue.Queue(maxsize=INBOX)
        self.key, self.key_problem = key, key_problem
        self.store = store
        self.check = check          # JSON bytes -> GainSet, raises GainError
        self.swap = swap            # (gain set, source) -> first sample decided with it
        self.active = active        # the running gain set
        self.source = source        # where the running set came from
        # the set a rollback returns to: read once here (before the loop runs), then kept
        # up to date by each activation (parsing a set in the server thread holds the GIL
        # in C code for ~1 ms, a delay the loop would feel)
        self.previous_id: str | None = store.previous_id() if store is not None else None
        self.limited = RateLimitedLog()
        self.bucket = TokenBucket(rate_frames_s, RATE_BURST)
        self.guard = gp.IsoTpGuard()
        self.clients: OrderedDict[bytes, _Client] = OrderedDict()
        self.refused: Counter[str] = Counter()
        self.transfer_errors: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()   # frames not handed on: rate, queue, stray
        self.malformed = 0                        # requests not answered
        self.accepted = 0
        self.last_refusal = ""
        # the loop's record of the swaps it made (ControllerNode.gain_switches)
        self.switches = switches if switches is not None else []
        self._packed_for: tuple[str, bytes] = ("", b"")
        self._stop = threading.Event()
        self.stack = isotp.TransportLayer(rxfn=self._rx, txfn=self._tx,
                                          address=gp.controller_address(),
                                          error_handler=self._isotp_error,
                                          params=dict(gp.ISOTP_PARAMS), read_timeout=0.05)
        self._thread = threading.Thread(target=self._serve, name="gain-service", daemon=True)

    # -- frames in and out (isotp's threads) --------------------------------------------------
    def _rx(self, timeout: float) -> isotp.CanMessage | None:
        """The next GAIN_REQ frame for the ISO-TP receiver from the service's own socket.
        Beyond the rate a transfer can have, frames are dropped and counted (a flood costs
        this thread a read each, and the loop nothing); the guard drops what cannot belong
        to the transfer in progress."""
        t_end = time.monotonic() + timeout
        while True:
            if self.shared:
                try:
                    m = self._inbox.get(timeout=max(0.0, t_end - time.monotonic()))
                except queue.Empty:
                    return None
                return self._admit(m)
            try:
                m = self.bus.recv(timeout=max(0.0, t_end - time.monotonic()))
            except MalformedFrame:
                self.dropped["malformed"] += 1
                continue
            except can.CanError as exc:
                self.transfer_errors[f"recv:{type(exc).__name__}"] += 1
                time.sleep(min(timeout, 0.05))  # a bus that went down: poll, do not spin
                return None
            if m is None:
                return None
            if m.arbitration_id != gp.GAIN_REQ or m.is_extended_id or m.is_error_frame:
                continue
            if not self.bucket.take(received_at(m)):
                self.dropped["rate"] += 1
                continue
            got = self._admit(m)
            if got is not None:
                return got

    def _admit(self, m: can.Message) -> isotp.CanMessage | None:
        """A GAIN_REQ frame for the ISO-TP receiver, or None: dropped (counted) by the
        guard as one that cannot belong to the transfer in progress."""
        data = bytes(m.data)
        if self.guard.admit(data, time.monotonic()):
            return isotp.CanMessage(arbitration_id=m.arbitration_id, data=data,
                                    dlc=len(data), extended_id=m.is_extended_id)
        self.dropped["stray"] += 1
        return None

    def feed(self, m: can.Message) -> None:
        """From the loop (shared mode): a GAIN_REQ frame it received. Beyond the rate a
        transfer can have, or with the inbox full, dropped and counted; never waits."""
        if m.is_extended_id or m.is_error_frame:
            return
        if not self.bucket.take(received_at(m)):
            self.dropped["rate"] += 1
            return
        try:
            self._inbox.put_nowait(m)
        except queue.Full:
            self.dropped["queue"] += 1

    def _tx(self, m: isotp.CanMessage) -> None:
        try:
            send_before(self.bus, can.Message(arbitration_id=m.arbitration_id,
                                              data=bytes(m.data), is_extended_id=False),
                        time.monotonic() + 0.05)
        except can.CanError as exc:
            self.transfer_errors[f"send:{type(exc).__name__}"] += 1

    def _isotp_error(self, exc: Exception) -> None:
        kind = {"ConsecutiveFrameTimeoutError": "transfer_incomplete",
                "UnexpectedConsecutiveFrameError": "transfer_out_of_order",
                "WrongSequenceNumberError": "transfer_out_of_order",
                "ReceptionInterruptedWithSingleFrameError": "transfer_interrupted",
                "ReceptionInterruptedWithFirstFrameError": "transfer_interrupted",
                "FrameTooLongError": "transfer_too_long"}.get(type(exc).__name__,
                                                              type(exc).__name__)
        self.transfer_errors[kind] += 1
        self.last_refusal = f"{kind}: {exc}"
        self.limited(kind, f"gain transfer: {kind} ({exc})")

    # -- the server thread -------------------------------------------------------------------
    def start(self, loop_bus: can.BusABC | None = None) -> None:
        """Start serving; ``loop_bus``: the loop's bus, which answers go out on (shared)."""
        if self.shared:
            self.bus = loop_bus
        # the loop thread must get the GIL back within 0.1 ms when this thread is busy
        # (JSON, numpy): CPython's default hand-over interval is 5 ms, over two deadlines
        sys.setswitchinterval(1e-4)
        self.stack.start()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.stack.stop()
        if self.own_bus:
            self.bus.shutdown()

    def _serve(self) -> None:
        while not self._stop.is_set():
            req = self.stack.recv(block=True, timeout=0.2)
            if req is None:
                continue
            resp = self.answer(bytes(req))
            if resp is not None:
                self.stack.send(resp)

    def answer(self, raw: bytes) -> bytes | None:
        """The response to one request (None: malformed, not answered); every refusal
        is counted and logged (at a bounded rate)."""
        req = gp.parse_request(raw)
        if req is None:
            self.malformed += 1
            self.limited("malformed", f"gain request malformed (not answered): "
                                      f"{raw[:12].hex()}")
            return None
        try:
            resp = self.handle(req)
        except Exception as exc:  # noqa: BLE001 - a request must never kill the server
            resp = self._no(req, "general_programming_failure",
                            f"internal error: {type(exc).__name__}: {exc}")
        if resp[0] == gp.NEGATIVE:
            nrc = gp.NRC_NAME.get(resp[2], "?")
            self.refused[nrc] += 1
            text = resp[3 + gp.CLIENT_LEN + gp.NONCE_LEN + 1:]
            if resp[3 + gp.CLIENT_LEN + gp.NONCE_LEN] == 1:
                text = text[:-gp.MAC_LEN]
            self.last_refusal = f"{nrc}: {text.decode('utf-8', 'replace')}"
            self.limited(f"refused:{nrc}", f"gain request refused: {self.last_refusal}")
        return resp

    # -- the services ------------------------------------------------------------------------
    def _no(self, req: gp.Request, nrc: str, reason: str) -> bytes:
        return gp.negative(req, nrc, reason, self.key)

    def _yes(self, req: gp.Request, body: bytes) -> bytes:
        return gp.positive(req, body, self.key)

    def _client(self, cid: bytes) -> _Client:
        c = self.clients.pop(cid, None) or _Client()
        c.t = time.monotonic()
        self.clients[cid] = c           # most recent last
        while len(self.clients) > MAX_CLIENTS:
            self.clients.popitem(last=False)
        return c

    def handle(self, req: gp.Request) -> bytes:
        if req.sid == gp.SID_SECURITY:
            return self._seed(req)
        if req.sid == gp.SID_READ:
            return self._read(req)
        if req.sid == gp.SID_DOWNLOAD:
            return self._download(req)
        if req.sid == gp.SID_TRANSFER:
            return self._transfer(req)
        if req.sid == gp.SID_EXIT:
            return self._exit(req)
        return self._routine(req)

    def _seed(self, req: gp.Request) -> bytes:
        if req.head[1:] != b"\x01" or req.rest:
            return self._no(req, "incorrect_length", "expected 27 01 CLIENT NONCE")
        if self.key is None:
            return self._no(req, "security_access_denied",
                            f"this controller has no usable key ({self.key_problem}): "
                            "it refuses all uploads")
        c = self._client(req.client)
        c.replaced, c.seed, c.seed_t = c.seed, os.urandom(gp.SEED_LEN), time.monotonic()
        return self._yes(req, c.seed)

    def _authentic(self, req: gp.Request, tag: bytes, body: bytes) -> tuple[str, str] | None:
        """None if the MAC is right for the seed issued to this client, else (NRC, what
        happened). The seed is used up either way."""
        if self.key is None:
            return ("security_access_denied",
                    f"this controller has no usable key ({self.key_problem})")
        c = self.clients.get(req.client)
        seed, replaced = (c.seed, c.replaced) if c else (None, None)
        if c is not None:
            c.seed = c.replaced = None
        fresh = seed is not None and time.monotonic() - c.seed_t <= SEED_LIFETIME_S
        if fresh and hmac.compare_digest(tag, gp.mac(self.key, seed, req.head, req.client,
                                                     req.nonce, body)):
            return None
        if replaced is not None and hmac.compare_digest(
                tag, gp.mac(self.key, replaced, req.head, req.client, req.nonce, body)):
            return ("request_sequence_error",
                    "the seed this request was signed with was replaced by a later seed "
                    "request with the same client id (another tool using it?): request a "
                    "new seed")
        if seed is None:
            return ("request_sequence_error",
                    "no seed for this client: request one (27 01) first (a seed is used "
                    "once, by the next write or routine)")
        if not fresh:
            return "request_sequence_error", f"the seed is older than {SEED_LIFETIME_S:g} s"
        return ("invalid_key",
                "authentication failed: wrong key, or the request was changed on the way")

    def info(self, client: bytes | None = None) -> dict[str, Any]:
        g = self.active()
        c = self.clients.get(client) if client else None
        return {"active_id": g.id, "source": self.source, "previous_id": self.previous_id,
                "staged_id": c.staged.id if c and c.staged else None,
                "staged_sets": sum(1 for x in self.clients.values() if x.staged),
                "key": self.key is not None, "persisted": self.store is not None,
                "accepted": self.accepted, "refused": dict(self.refused),
                "transfer_errors": dict(self.transfer_errors),
                "dropped_frames": dict(self.dropped), "malformed": self.malformed,
                "last_refusal": self.last_refusal, "switches": self.switches[-5:]}

    def _read(self, req: gp.Request) -> bytes:
        if req.rest:
            return self._no(req, "incorrect_length", "expected 22 DID(2) CLIENT NONCE")
        did = int.from_bytes(req.head[1:3], "big")
        if did == gp.DID_INFO:
            body = json.dumps(self.info(req.client), sort_keys=True).encode()
        elif did == gp.DID_GAINS:
            body = self._packed(self.active())
        else:
            return self._no(req, "request_out_of_range", f"no data identifier 0x{did:04x}")
        return self._yes(req, body)

    def _packed(self, g: GainSet) -> bytes:
        """The wire form of a gain set, made once per set, not per read-back (serialising
        and compressing the default set takes 0.7 ms of this process's time)."""
        if self._packed_for[0] != g.id:
            self._packed_for = (g.id, gp.pack_gains(g.doc))
        return self._packed_for[1]

    def _download(self, req: gp.Request) -> bytes:
        """RequestDownload: authenticated; announces the size and SHA-256 of a payload."""
        if len(req.rest) != gp.MAC_LEN + 4 + 32:
            return self._no(req, "incorrect_length",
                            "expected 34 CLIENT NONCE MAC(32) SIZE(4) SHA256(32)")
        tag, body = req.rest[:gp.MAC_LEN], req.rest[gp.MAC_LEN:]
        why = self._authentic(req, tag, body)
        if why:
            return self._no(req, *why)
        size = int.from_bytes(body[:4], "big")
        if not 0 < size <= gp.MAX_GAIN_BYTES:
            return self._no(req, "request_out_of_range",
                            f"size {size} outside 1..{gp.MAX_GAIN_BYTES} bytes")
        self._client(req.client).download = _Download(size, body[4:])
        return self._yes(req, gp.BLOCK_BYTES.to_bytes(2, "big"))

    def _transfer(self, req: gp.Request) -> bytes:
        """TransferData: one block, checked by its CRC-32; a repeat of the last block (its
        answer was lost) is acknowledged again and not appended."""
        c = self.clients.get(req.client)
        dl = c.download if c else None
        if dl is None or time.monotonic() - dl.t > SEED_LIFETIME_S:
            return self._no(req, "request_sequence_error",
                            "no download in progress for this tool: request one (34) first")
        if len(req.rest) < 4 or len(req.rest) - 4 > gp.BLOCK_BYTES:
            return self._no(req, "incorrect_length",
                            f"expected 36 SEQ CLIENT NONCE CRC32(4) DATA(<= {gp.BLOCK_BYTES})")
        seq, crc, data = req.head[1], req.rest[:4], req.rest[4:]
        if gp.crc32(data) != crc:
            return self._no(req, "transfer_data_suspended",
                            f"block {seq} arrived changed (CRC-32): send it again")
        if seq == (dl.seq - 1) & 0xFF and crc == dl.last_crc:
            return self._yes(req, b"")  # the same block again: already kept
        if seq != dl.seq:
            return self._no(req, "wrong_block_sequence_counter",
                            f"block {seq}, expected {dl.seq}")
        if len(dl.buf) + len(data) > dl.size:
            return self._no(req, "request_out_of_range", "more data than announced")
        dl.buf += data
        dl.seq, dl.last_crc, dl.t = (dl.seq + 1) & 0xFF, crc, time.monotonic()
        return self._yes(req, b"")

    def _exit(self, req: gp.Request) -> bytes:
        """RequestTransferExit: the payload as announced, then every check; staged."""
        c = self.clients.get(req.client)
        dl = c.download if c else None
        if dl is None:
            return self._no(req, "request_sequence_error", "no download in progress")
        if req.rest:
            return self._no(req, "incorrect_length", "expected 37 CLIENT NONCE")
        c.download = None
        if len(dl.buf) != dl.size:
            return self._no(req, "request_sequence_error",
                            f"{len(dl.buf)} of {dl.size} bytes received")
        if hashlib.sha256(dl.buf).digest() != dl.digest:
            return self._no(req, "request_out_of_range",
                            "the payload is not the one announced (SHA-256)")
        try:
            g = self.check(gp.unpack_gains(bytes(dl.buf)))
        except (GainError, ValueError) as exc:
            return self._no(req, "request_out_of_range", f"gain set refused: {exc}")
        c.staged = g
        log.info("gain set %s passed every check; staged for tool %s", g.id, req.client.hex())
        return self._yes(req, g.id.encode())

    def _routine(self, req: gp.Request) -> bytes:
        if req.head[1] != 0x01 or len(req.rest) != gp.MAC_LEN + gp.ID_LEN:
            return self._no(req, "incorrect_length",
                            "expected 31 01 RID(2) CLIENT NONCE MAC(32) ID(12)")
        rid = int.from_bytes(req.head[2:4], "big")
        if rid not in (gp.RID_ACTIVATE, gp.RID_ROLLBACK):
            return self._no(req, "request_out_of_range", f"no routine 0x{rid:04x}")
        tag, want = req.rest[:gp.MAC_LEN], req.rest[gp.MAC_LEN:]
        why = self._authentic(req, tag, want)
        if why:
            return self._no(req, *why)
        want_id = want.decode("ascii", "replace")
        if self.store is None:
            return self._no(req, "conditions_not_correct",
                            "no state directory: a new set could not be persisted")
        current = self.active()
        client = self._client(req.client)
        if rid == gp.RID_ACTIVATE:
            new = client.staged
            if new is None:
                return self._no(req, "request_sequence_error",
                                "nothing staged by this tool: write a gain set first")
            if new.id != want_id:
                return self._no(req, "request_out_of_range",
                                f"set {want_id} is not the one this tool staged ({new.id})")
            source = "upload"
        else:
            raw = self.store.previous_bytes()
            if raw is None:
                return self._no(req, "conditions_not_correct", "there is no previous set")
            try:
                new = self.check(raw)
            except (GainError, ValueError) as exc:
                return self._no(req, "conditions_not_correct", f"previous set unusable: {exc}")
            if new.id != want_id:
                return self._no(req, "request_out_of_range",
                                f"the previous set is {new.id}, not {want_id}")
            source = "rollback"
        try:
            self.store.commit(new.doc, source, current=current.doc)
        except OSError as exc:
            return self._no(req, "general_programming_failure",
                            f"could not persist the set: {exc}; the running set stays")
        try:
            k = self.swap(new, source)
        except GainError as exc:
            return self._no(req, "conditions_not_correct",
                            f"{exc}; {current.id} stays active (the new set is persisted "
                            "and is tried again at the next start)")
        if k < 0:
            return self._no(req, "conditions_not_correct",
                            f"the loop did not take set {new.id} at a sample boundary; "
                            f"{current.id} stays active (the new set is persisted and "
                            "becomes active at the next start)")
        self.previous_id, self.source = current.id, source
        if rid == gp.RID_ACTIVATE:
            client.staged = None
        self.accepted += 1
        log.info("gain set %s (%s) decides from sample %d; previous %s", new.id, source, k,
                 current.id)
        body = json.dumps({"id": new.id, "sample": k, "previous_id": current.id,
                           "source": source}).encode()
        return self._yes(req, body)


def make_check(params: Any, running: GainSet | None = None) -> Callable[[bytes], GainSet]:
    """The full check of a gain set for a controller with ``params``: every check of
    ``gains.parse`` plus ``gains.check_model`` against its own design model. With
    ``running`` (the set it runs), a set must also have that set's structure (a swap keeps
    the state layout); without, the model of the set's own structure (a start)."""
    from ddhcd_rt.control.gains import check_model, parse
    from ddhcd_rt.control.model import build_model

    fp, ts = params.fingerprint(), params.ddm.sample_period_s
    models: dict[tuple[str, str, bool], Any] = {}

    def model_for(g: GainSet) -> Any:
        key = (g.kind, g.timing, g.n_p == 6)
        if key not in models:
            models[key] = build_model(params, *key)
        return models[key]

    fixed = None
    if running is not None:
        fixed = model_for(running)
        check_model(running, fixed, params)

    def check(text: bytes) -> GainSet:
        g = parse(text, fp, ts)
        check_model(g, fixed if fixed is not None else model_for(g), params)
        return g

    return check


def attach(node: Any, check: Callable[[bytes], GainSet], store: GainStore | None,
           key_file: str | None, source: str, bus_spec: str) -> GainServer:
    """A gain service for a ControllerNode: on a socket of its own on ``bus_spec`` where
    the kernel filters (receive filter: GAIN_REQ only), else fed by the loop (the loop's
    receive filter must pass GAIN_REQ then: ``loop_receive_ids``); with the key from
    ``key_file`` (a key that cannot be used is said in the log, and uploads are refused
    with that reason)."""
    key, problem = None, "no key file configured"
    if key_file:
        try:
            key = gp.load_key(key_file)
        except gp.KeyFileError as exc:
            problem = str(exc)
    if key is None:
        log.warning("gain uploads refused: %s", problem)
    own = filters_in_kernel(bus_spec)
    bus = open_bus(bus_spec, receive_ids=(gp.GAIN_REQ,)) if own else None
    node.service = GainServer(bus, key=key, key_problem=problem, store=store,
                               check=check, swap=node.request_swap, active=lambda: node.ctl.g,
                               source=source, switches=node.gain_switches, own_bus=own,
                               shared=not own)
    if not own:
        node.gain_inbox = node.service.feed
    return node.service


def loop_receive_ids(bus_spec: str, ids: tuple[int, ...]) -> tuple[int, ...]:
    """The loop's receive filter on ``bus_spec`` with a gain service: ``ids``, and GAIN_REQ
    where the service has no socket of its own (no kernel filters: the loop feeds it)."""
    return ids if filters_in_kernel(bus_spec) else (*ids, gp.GAIN_REQ)
