"""The gain service's requests and answers (docs/protocol.md, "Gain transfer"), with no
transport: ``GainService.answer(request bytes) -> response bytes`` (None: malformed, not
answered). The ISO-TP transport around it is ``runtime.gain_transport``; the wiring of
the two for a controller is ``runtime.gain_server``.

A UDS-style exchange, authenticated with the upload key: a seed (27 01) per signed
request; RequestDownload (34, signed) announces the payload's size and SHA-256;
TransferData (36) blocks, each with its CRC-32; RequestTransferExit (37) runs every check
of a gain set and stages it for its tool; RoutineControl (31 01, signed) activates the
staged set or rolls back to the previous one: the set is persisted first, then handed to
the loop (``runtime.swap``). Every refusal is answered with its reason and counted; each
handler returns a ``Reply``, encoded (and MAC-sealed) once, in ``answer``.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import math
import os
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ddhcd_rt.control.gains import GainError, GainSet
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire import gain_transfer as gp

log = logging.getLogger(__name__)

SEED_LIFETIME_S = 30.0
MAX_CLIENTS = 16            # tools with a seed or a staged set at one time (oldest dropped)
LOG_EVERY_S = 10.0          # per kind of event, one log line per this many seconds


@dataclass(frozen=True)
class Reply:
    """A handler's answer: the positive response's body, or a refusal (its NRC name and
    the reason said to the tool)."""

    body: bytes = b""
    nrc: str | None = None
    reason: str = ""


class RateLimitedLog:
    """At most one line per kind of event every ``every_s`` (warnings of this module's
    logger); the lines held back are counted and said with the next one of that kind."""

    def __init__(self, every_s: float = LOG_EVERY_S,
                 logger: logging.Logger | None = None) -> None:
        self.every = every_s
        self.log = logger or log
        self._last: dict[str, float] = {}
        self.suppressed: Counter[str] = Counter()

    def __call__(self, kind: str, line: str) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) < self.every:
            self.suppressed[kind] += 1
            return
        self._last[kind] = now
        held = self.suppressed.pop(kind, 0)
        self.log.warning("%s%s", line, f" ({held} more like it in the last {self.every:g} s)"
                    if held else "")


class _Download:
    """A payload coming in blocks: announced size and SHA-256, what came so far."""

    __slots__ = ("size", "digest", "session", "buf", "seq", "last_tag", "t")

    def __init__(self, size: int, digest: bytes, session: bytes) -> None:
        self.size, self.digest = size, digest
        self.session = session    # the blocks' MAC key (gp.block_session)
        self.buf = bytearray()
        self.seq = 1              # the next block's sequence counter (UDS: from 1)
        self.last_tag = b""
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
        self.staged: GainSet | None = None   # only an exit (37) stages a set
        self.t = time.monotonic()

    @property
    def holds(self) -> bool:
        """A staged set or a download in progress: more than a seed to lose."""
        return self.staged is not None or self.download is not None


class GainService:
    """The services of one controller. ``check``: JSON bytes -> GainSet (raises
    GainError); ``swaps``: the hand-off to the loop; ``active``: the running set;
    ``source``: where it came from; ``extra``: more counters for the report (the
    transport's)."""

    def __init__(self, *, key: bytes | None, key_problem: str, store: GainStore | None,
                 check: Callable[[bytes], GainSet], swaps: GainSwaps,
                 active: Callable[[], GainSet], source: str,
                 extra: Callable[[], dict[str, Any]] | None = None) -> None:
        self.key, self.key_problem = key, key_problem
        self.store = store
        self.check = check
        self.swaps = swaps
        self.active = active
        self.source = source
        self.extra = extra
        # the set a rollback returns to: read once here (before the loop runs), then kept
        # up to date by each activation (parsing a set in the server thread holds the GIL
        # in C code for ~1 ms, a delay the loop would feel)
        self.previous_id: str | None = store.previous_id() if store is not None else None
        self.limited = RateLimitedLog()
        self.clients: OrderedDict[bytes, _Client] = OrderedDict()
        self.refused: Counter[str] = Counter()
        self.malformed = 0                        # requests not answered
        self.accepted = 0
        self.last_refusal = ""
        #: the chamber health monitor's retest (``ChamberGuard.retest``; None: no monitor)
        self.retest: Callable[[int | None, int | None], list[dict[str, Any]]] | None = None
        self._packed_for: tuple[str, bytes] = ("", b"")

    def note_refusal(self, text: str) -> None:
        """A refusal outside the services (an ISO-TP error of the transport): the last
        refusal the report names."""
        self.last_refusal = text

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
            reply = self.handle(req)
        except Exception as exc:  # noqa: BLE001 - a request must never kill the server
            reply = Reply(nrc="general_programming_failure",
                          reason=f"internal error: {type(exc).__name__}: {exc}")
        if reply.nrc is None:
            return gp.positive(req, reply.body, self.key)
        self.refused[reply.nrc] += 1
        self.last_refusal = f"{reply.nrc}: {reply.reason}"
        self.limited(f"refused:{reply.nrc}", f"gain request refused: {self.last_refusal}")
        return gp.negative(req, reply.nrc, reply.reason, self.key)

    # -- the services ------------------------------------------------------------------------
    @staticmethod
    def _no(req: gp.Request, nrc: str, reason: str) -> Reply:
        return Reply(nrc=nrc, reason=reason)

    @staticmethod
    def _yes(req: gp.Request, body: bytes) -> Reply:
        return Reply(body)

    def _client(self, cid: bytes) -> _Client:
        """The entry of tool ``cid`` (made if new), the table kept at MAX_CLIENTS: first
        entries whose seed expired and that hold nothing else go; then the newest entry
        that holds only a seed (not ``cid``'s): a flood of seed requests under random ids
        evicts its own entries, never a tool that staged a set or is downloading one, nor
        one whose seed is older than the flood; only when every entry holds more, the
        oldest."""
        c = self.clients.pop(cid, None) or _Client()
        now = c.t = time.monotonic()
        self.clients[cid] = c           # most recent last
        if len(self.clients) <= MAX_CLIENTS:
            return c
        for k, x in list(self.clients.items()):
            if k != cid and not x.holds and now - x.seed_t > SEED_LIFETIME_S:
                del self.clients[k]
        while len(self.clients) > MAX_CLIENTS:
            seed_only = [k for k, x in self.clients.items() if k != cid and not x.holds]
            if seed_only:
                del self.clients[seed_only[-1]]
            else:
                self.clients.popitem(last=False)
        return c

    def handle(self, req: gp.Request) -> Reply:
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

    def _seed(self, req: gp.Request) -> Reply:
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
        """None if the MAC is right for the seed issued to this client (the seed is used
        up: a replay finds none), else (NRC, what happened). A request whose MAC is wrong
        leaves the seed as it was: anyone on the bus can send one under a tool's client
        id, and must not spend the seed that tool is about to sign with."""
        if self.key is None:
            return ("security_access_denied",
                    f"this controller has no usable key ({self.key_problem})")
        c = self.clients.get(req.client)
        seed, replaced = (c.seed, c.replaced) if c else (None, None)
        fresh = seed is not None and time.monotonic() - c.seed_t <= SEED_LIFETIME_S
        if fresh and hmac.compare_digest(tag, gp.mac(self.key, seed, req.head, req.client,
                                                     req.nonce, body)):
            c.seed = c.replaced = None
            return None
        if c is not None and seed is not None and not fresh:
            c.seed = None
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
        """The service's report (DID_INFO), for ``client``'s staged set; the wiring adds
        the transport's counters (``extra``)."""
        g = self.active()
        c = self.clients.get(client) if client else None
        return {"active_id": g.id, "source": self.source, "previous_id": self.previous_id,
                "staged_id": c.staged.id if c and c.staged else None,
                "staged_sets": sum(1 for x in self.clients.values() if x.staged),
                "key": self.key is not None, "persisted": self.store is not None,
                "accepted": self.accepted, "refused": dict(self.refused),
                "malformed": self.malformed,
                "last_refusal": self.last_refusal, "switches": self.swaps.switches[-5:],
                **(self.extra() if self.extra is not None else {})}

    def _read(self, req: gp.Request) -> Reply:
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

    def _download(self, req: gp.Request) -> Reply:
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
        assert self.key is not None   # _authentic passed
        self._client(req.client).download = _Download(size, body[4:],
                                                      gp.block_session(self.key, tag))
        return self._yes(req, gp.BLOCK_BYTES.to_bytes(2, "big"))

    def _transfer(self, req: gp.Request) -> Reply:
        """TransferData: one block, checked by its MAC under the download's session key
        (a changed or made-up block changes nothing); a repeat of the last block (its
        answer was lost) is acknowledged again and not appended."""
        c = self.clients.get(req.client)
        dl = c.download if c else None
        if dl is None or time.monotonic() - dl.t > SEED_LIFETIME_S:
            return self._no(req, "request_sequence_error",
                            "no download in progress for this tool: request one (34) first")
        n_tag = gp.BLOCK_MAC_LEN
        if len(req.rest) < n_tag or len(req.rest) - n_tag > gp.BLOCK_BYTES:
            return self._no(req, "incorrect_length",
                            f"expected 36 SEQ CLIENT NONCE BMAC({n_tag}) DATA(<= "
                            f"{gp.BLOCK_BYTES})")
        seq, tag, data = req.head[1], req.rest[:n_tag], req.rest[n_tag:]
        if not hmac.compare_digest(tag, gp.block_mac(dl.session, req.head, req.client,
                                                     req.nonce, data)):
            return self._no(req, "transfer_data_suspended",
                            f"block {seq} arrived changed (its MAC does not match): send "
                            "it again")
        if seq == (dl.seq - 1) & 0xFF and tag == dl.last_tag:
            return self._yes(req, b"")  # the same request again: already kept
        if seq != dl.seq:
            return self._no(req, "wrong_block_sequence_counter",
                            f"block {seq}, expected {dl.seq}")
        if len(dl.buf) + len(data) > dl.size:
            return self._no(req, "request_out_of_range", "more data than announced")
        dl.buf += data
        dl.seq, dl.last_tag, dl.t = (dl.seq + 1) & 0xFF, tag, time.monotonic()
        return self._yes(req, b"")

    def _exit(self, req: gp.Request) -> Reply:
        """RequestTransferExit: the payload as announced, then every check; staged.

        A 37 carries no MAC (anyone on the bus can send one under a tool's client id), so
        it changes nothing it cannot finish: one before the whole payload is in leaves
        the download as it was; one again after the set was staged answers the same.
        The payload itself was announced, signed, by its SHA-256 (34)."""
        c = self.clients.get(req.client)
        dl = c.download if c else None
        if req.rest:
            return self._no(req, "incorrect_length", "expected 37 CLIENT NONCE")
        if dl is None:
            if c is not None and c.staged is not None:   # the same exit again
                return self._yes(req, c.staged.id.encode())
            return self._no(req, "request_sequence_error", "no download in progress")
        if len(dl.buf) != dl.size:
            return self._no(req, "request_sequence_error",
                            f"{len(dl.buf)} of {dl.size} bytes received")
        c.download = None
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

    def _retest(self, req: gp.Request) -> Reply:
        """The failed chambers (of BANK, INDEX; 0xFF: all) are probed at the next sample."""
        if len(req.rest) != gp.MAC_LEN + 2:
            return self._no(req, "incorrect_length",
                            "expected 31 01 FF 02 CLIENT NONCE MAC(32) BANK INDEX")
        tag, sel = req.rest[:gp.MAC_LEN], req.rest[gp.MAC_LEN:]
        why = self._authentic(req, tag, sel)
        if why:
            return self._no(req, *why)
        bank = None if sel[0] == gp.ANY else sel[0]
        index = None if sel[1] == gp.ANY else sel[1]
        if bank not in (None, 0, 1):
            return self._no(req, "request_out_of_range",
                            f"bank {sel[0]}: 0 (piston), 1 (rod) or 0xFF (both)")
        if self.retest is None:
            return self._no(req, "conditions_not_correct",
                            "this controller runs no chamber health monitor (--no-health)")
        chambers = self.retest(bank, index)
        self.accepted += 1
        log.info("chamber retest for tool %s: %d failed chamber(s) probed at the next "
                 "sample", req.client.hex(), len(chambers))
        return self._yes(req, json.dumps({"probing": chambers}).encode())

    def _routine(self, req: gp.Request) -> Reply:
        if req.head[1:] == b"\x01" + gp.RID_RETEST.to_bytes(2, "big"):
            return self._retest(req)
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
            k = self.swaps.request(new, source)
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
