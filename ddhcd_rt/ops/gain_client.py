"""The tool's side of the gain transfer (``ddhcd gains ...``): ``GainSession`` builds the
requests and checks the answers on any link (no transport in it: a test gives it the
service itself); ``GainClient`` is a session over ISO-TP on a CAN bus to a running
controller. Each request has this tool's client id and a fresh nonce; only the answers to
its own requests are taken (another tool on the bus is ignored), and with a key each
answer's MAC is checked, so a node without the key cannot answer in the controller's
place. Refusals are raised with the controller's reason (``TransferRefused``)."""

from __future__ import annotations

import json
import os
import time
from typing import Any, Protocol

import can
import isotp

from ddhcd_rt.core.errors import TransferRefused
from ddhcd_rt.wire import gain_transfer as gp
from ddhcd_rt.wire.bus import MalformedFrame, open_bus, received_at
from ddhcd_rt.wire.protocol import GAIN_RESP

TRIES = 4                # sends of one request that may be sent again
BLOCK_TRIES = 8          # sends of one block before the upload gives up
ANSWER_TIMEOUT_S = 2.0   # wait before sending again (an answer takes ms here, 14 times
#                          that in the slow vcan guest)
RESEND = ("invalid_key", "no_response")  # a signed request changed or lost on the way


class Link(Protocol):
    """What carries the requests: ``send`` one request; ``recv`` the next answer that
    came within ``timeout_s`` (None: none came), whichever request it answers."""

    def send(self, req: bytes) -> None: ...

    def recv(self, timeout_s: float) -> bytes | None: ...


class GainSession:
    """One tool's side of the exchange, on any ``link``: each request built with this
    tool's client id and a fresh nonce (signed ones with the MAC over a seed); of the
    answers, only those to this request are taken (``ignored`` counts the others), and
    with ``key`` each answer's MAC is checked, so a node without the key cannot answer in
    the controller's place. Refusals are raised (``TransferRefused``, the controller's
    NRC and reason). ``key``: the upload key; needed to write or activate (without it,
    answers are taken on trust: ``show`` only)."""

    def __init__(self, link: Link, *, key: bytes | None = None, timeout_s: float = 15.0,
                 client: bytes | None = None) -> None:
        self.link = link
        self.timeout = timeout_s
        self.key = key
        self.client = client or os.urandom(gp.CLIENT_LEN)
        self.ignored = 0          # answers that were not for this tool's requests
        self.forged = 0           # answers to its requests that were not authentic
        self.resent = 0           # blocks sent again (changed on the way, or unanswered)
        self.download_mac: bytes | None = None   # of its last accepted download request

    # -- requests -----------------------------------------------------------------------
    def build(self, head: bytes, body: bytes = b"", signed: bool = False,
              seed: bytes | None = None) -> bytes:
        """A request from this tool with a fresh nonce; ``signed``: with the MAC over the
        seed (a new one is requested unless given)."""
        nonce = os.urandom(gp.NONCE_LEN)
        tag = b""
        if signed:
            if self.key is None:
                raise TransferRefused("no_key", "this request needs the upload key (--key)")
            seed = self.seed() if seed is None else seed
            tag = gp.mac(self.key, seed, head, self.client, nonce, body)
        return gp.build_request(head, self.client, nonce, body, tag)

    def send(self, req: bytes, timeout_s: float | None = None) -> bytes:
        """Send ``req``; the body of the controller's positive answer to it, or raise. An
        answer to it that is not authentic (its MAC does not match the key: a node
        answering in the controller's place, or a wrong key) is counted (``forged``) and
        the wait goes on for the controller's own; when none came, that is the error."""
        self.link.send(req)
        t_end = time.monotonic() + (self.timeout if timeout_s is None else timeout_s)
        forged: TransferRefused | None = None
        while (rem := t_end - time.monotonic()) > 0:
            resp = self.link.recv(rem)
            try:
                answer = gp.open_response(req, resp, self.key)
            except TransferRefused as exc:
                self.forged += 1
                forged = exc
                continue
            if answer is None:
                if resp is not None:
                    self.ignored += 1
                continue
            return gp.check_response(req, answer)
        if forged is not None:
            raise forged
        raise TransferRefused("no_response", "no response from the controller (is it "
                                             "running on this bus?)")

    def block(self, seq: int, data: bytes) -> bytes:
        """A TransferData request for block ``seq`` of the download this tool's last
        accepted download request (34) opened: its MAC under that download's session
        key (gain_transfer.block_session)."""
        if self.key is None or self.download_mac is None:
            raise TransferRefused("request_sequence_error",
                                  "no download of this tool to send a block of")
        head = bytes([gp.SID_TRANSFER, seq & 0xFF])
        nonce = os.urandom(gp.NONCE_LEN)
        tag = gp.block_mac(gp.block_session(self.key, self.download_mac), head,
                           self.client, nonce, data)
        return gp.build_request(head, self.client, nonce, tag + data)

    def request(self, head: bytes, body: bytes = b"", signed: bool = False,
                retry_on: tuple[str, ...] = ()) -> bytes:
        """Send a request, again (a new nonce, and a new seed if signed) while the answer
        is a refusal in ``retry_on``, up to TRIES times. Each attempt waits ANSWER_TIMEOUT_S
        (at most the tool's timeout) when it may be retried, else the whole timeout."""
        tries = TRIES if retry_on else 1
        for attempt in range(tries):
            last = attempt == tries - 1
            wait = self.timeout if last else min(self.timeout, ANSWER_TIMEOUT_S)
            req = self.build(head, body, signed)
            try:
                out = self.send(req, timeout_s=wait)
            except TransferRefused as exc:
                if exc.nrc not in retry_on or last:
                    raise
                self.resent += 1
                continue
            if head[:1] == bytes([gp.SID_DOWNLOAD]):   # the session of its blocks
                parsed = gp.parse_request(req)
                assert parsed is not None
                self.download_mac = parsed.rest[:gp.MAC_LEN]
            return out
        raise AssertionError("unreachable")  # pragma: no cover

    def seed(self) -> bytes:
        return self.request(bytes([gp.SID_SECURITY, 0x01]),
                            retry_on=("no_response",))[:gp.SEED_LEN]

    def read(self, did: int) -> bytes:
        return self.request(bytes([gp.SID_READ]) + did.to_bytes(2, "big"),
                            retry_on=("no_response",))

    def show(self) -> dict[str, Any]:
        info = json.loads(self.read(gp.DID_INFO))
        info["answer_authenticated"] = self.key is not None
        return info

    def write(self, payload: bytes, set_id: str | None = None) -> str:
        """Download ``payload`` (a packed gain set, id ``set_id`` if known) in blocks; the
        id of the staged set.

        On a shared bus a foreign frame can get into any request: a signed request that
        arrived changed is refused as ``invalid_key`` by a controller whose answers carry
        this tool's key (so the key is right and the request was changed on the way), and
        is sent again with a new seed; a block that arrived changed (CRC) or was not
        answered is sent again; each counts in ``resent``. A request changed so much that
        the answer is for another tool is not answered for this one: it is sent again
        after ANSWER_TIMEOUT_S."""
        self.request(bytes([gp.SID_DOWNLOAD]), gp.announce(payload),
                     signed=True, retry_on=RESEND)
        for i, at in enumerate(range(0, len(payload), gp.BLOCK_BYTES)):
            req = self.block(i + 1, payload[at:at + gp.BLOCK_BYTES])
            for attempt in range(BLOCK_TRIES):
                try:
                    self.send(req, timeout_s=min(self.timeout, ANSWER_TIMEOUT_S))
                    break
                except TransferRefused as exc:
                    if exc.nrc not in ("transfer_data_suspended", "no_response") \
                            or attempt == BLOCK_TRIES - 1:
                        raise
                    self.resent += 1
        try:
            return self.request(bytes([gp.SID_EXIT]), retry_on=("no_response",)).decode()
        except TransferRefused as exc:
            # an exit carried out whose answer was lost: the retry finds nothing to finish,
            # and the set is staged
            if exc.nrc == "request_sequence_error" and set_id is not None \
                    and self.show()["staged_id"] == set_id:
                return set_id
            raise

    def routine(self, rid: int, set_id: str) -> dict[str, Any]:
        """Activate (or roll back to) ``set_id``. A request changed on the way is sent
        again; one whose answer never came is checked against the controller's report: if
        the set is active, it was carried out."""
        head = bytes([gp.SID_ROUTINE, 0x01]) + rid.to_bytes(2, "big")
        try:
            return json.loads(self.request(head, set_id.encode("ascii"), signed=True,
                                           retry_on=("invalid_key",)))
        except TransferRefused as exc:
            if exc.nrc != "no_response":
                raise
            info = self.show()
            done = [s for s in info["switches"] if s["id"] == set_id]
            if info["active_id"] != set_id or not done:
                raise
            return {"id": set_id, "sample": done[-1]["sample"],
                    "previous_id": done[-1]["previous"], "source": done[-1]["source"]}

    def retest(self, bank: int | None = None, index: int | None = None) -> dict[str, Any]:
        """Ask the controller to probe its failed chambers (of ``bank``: 0 piston, 1 rod;
        ``index``; None: all) at the next sample; returns {"probing": [the chambers]}.
        Whether a probe brings one back shows in ``ddhcd status`` a few revolutions on."""
        head = bytes([gp.SID_ROUTINE, 0x01]) + gp.RID_RETEST.to_bytes(2, "big")
        sel = bytes([gp.ANY if bank is None else bank, gp.ANY if index is None else index])
        return json.loads(self.request(head, sel, signed=True, retry_on=("invalid_key",)))

    def upload(self, doc: dict[str, Any]) -> dict[str, Any]:
        """Write, activate, read back; returns the activation (id, sample, previous_id).

        The read-back is the controller's own report of its active set (``show``): with
        the key, an authenticated answer, so it proves the set runs."""
        staged = self.write(gp.pack_gains(doc), set_id=doc.get("id"))
        done = self.routine(gp.RID_ACTIVATE, staged)
        back = self.show()
        if back["active_id"] != staged or done["id"] != staged:
            raise TransferRefused("read_back",
                                  f"read back {back['active_id']!r}, expected {staged!r}")
        return done

    def rollback(self) -> dict[str, Any]:
        """Back to the previous set (the one ``show`` names as previous)."""
        prev = self.show()["previous_id"]
        if prev is None:
            raise TransferRefused("conditions_not_correct", "there is no previous set")
        return self.routine(gp.RID_ROLLBACK, prev)


class IsoTpLink:
    """ISO-TP (can-isotp) on the tool's addresses, on its own socket (GAIN_RESP only); the
    guard drops frames that cannot belong to the answer being received."""

    def __init__(self, bus_spec: str) -> None:
        self.guard = gp.IsoTpGuard()
        self.bus = open_bus(bus_spec, receive_ids=(GAIN_RESP,))
        self.stack = isotp.TransportLayer(rxfn=self._rx, txfn=self._tx,
                                          address=gp.tool_address(),
                                          params=dict(gp.TOOL_ISOTP), read_timeout=0.02)
        self.stack.start()

    def send(self, req: bytes) -> None:
        self.stack.send(req)

    def recv(self, timeout_s: float) -> bytes | None:
        resp = self.stack.recv(block=True, timeout=timeout_s)
        return None if resp is None else bytes(resp)

    def close(self) -> None:
        self.stack.stop()
        self.bus.shutdown()

    def _rx(self, timeout: float) -> isotp.CanMessage | None:
        t_end = time.monotonic() + timeout
        while (rem := t_end - time.monotonic()) > 0:
            try:
                m = self.bus.recv(timeout=rem)
            except MalformedFrame:
                continue
            if m is None:
                return None
            data = bytes(m.data)
            if self.guard.admit(data, received_at(m)):
                return isotp.CanMessage(arbitration_id=m.arbitration_id, data=data,
                                        dlc=len(data), extended_id=m.is_extended_id)
        return None

    def _tx(self, m: isotp.CanMessage) -> None:
        self.bus.send(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data),
                                  is_extended_id=False))


class GainClient(GainSession):
    """A tool on a CAN bus: ``with GainClient("socketcan:can0", key=k) as c: c.show()``."""

    def __init__(self, bus_spec: str, timeout_s: float = 15.0, key: bytes | None = None
                 ) -> None:
        super().__init__(IsoTpLink(bus_spec), key=key, timeout_s=timeout_s)

    def __enter__(self) -> GainClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.link.close()
