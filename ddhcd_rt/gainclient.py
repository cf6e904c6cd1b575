"""The tool's side of the gain transfer (``ddhcd gains ...``): requests over ISO-TP to a
running controller, each with this tool's client id and a fresh nonce; only the answers to
its own requests are taken (another tool on the bus is ignored), and with a key each
answer's MAC is checked, so a node without the key cannot answer in the controller's
place. Refusals are raised with the controller's reason (``TransferRefused``)."""

from __future__ import annotations

import hashlib
import json
import os
import time
from typing import Any

import can
import isotp

from . import gainproto as gp
from .bus import MalformedFrame, open_bus
from .errors import TransferRefused
from .protocol import GAIN_RESP

BLOCK_TRIES = 8          # sends of one block before the upload gives up
BLOCK_TIMEOUT_S = 2.0    # wait for a block's answer (a transfer of 256 bytes: ~40 ms)


class GainClient:
    """One tool on one bus: ``with GainClient("socketcan:can0", key=k) as c: c.show()``.

    ``key``: the upload key; needed to write or activate, and to check that an answer
    comes from the controller (without it, answers are taken on trust: ``show`` only).
    """

    def __init__(self, bus_spec: str, timeout_s: float = 15.0, key: bytes | None = None
                 ) -> None:
        self.timeout = timeout_s
        self.key = key
        self.client = os.urandom(gp.CLIENT_LEN)
        self.ignored = 0          # answers that were not for this tool's requests
        self.resent = 0           # blocks sent again (changed on the way, or unanswered)
        self.guard = gp.IsoTpGuard()
        self.bus = open_bus(bus_spec, receive_ids=(GAIN_RESP,))
        self.stack = isotp.TransportLayer(rxfn=self._rx, txfn=self._tx,
                                          address=gp.tool_address(),
                                          params=dict(gp.ISOTP_PARAMS), read_timeout=0.02)
        self.stack.start()

    def __enter__(self) -> GainClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.stack.stop()
        self.bus.shutdown()

    # -- frames -------------------------------------------------------------------------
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
            if self.guard.admit(data, time.monotonic()):
                return isotp.CanMessage(arbitration_id=m.arbitration_id, data=data,
                                        dlc=len(data), extended_id=m.is_extended_id)
        return None

    def _tx(self, m: isotp.CanMessage) -> None:
        self.bus.send(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data),
                                  is_extended_id=False))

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
        """Send ``req``; the body of the controller's positive answer to it, or raise."""
        self.stack.send(req)
        t_end = time.monotonic() + (self.timeout if timeout_s is None else timeout_s)
        while (rem := t_end - time.monotonic()) > 0:
            resp = self.stack.recv(block=True, timeout=rem)
            answer = gp.open_response(req, None if resp is None else bytes(resp), self.key)
            if answer is None:
                if resp is not None:
                    self.ignored += 1
                continue
            return gp.check_response(req, answer)
        raise TransferRefused("no_response", "no response from the controller (is it "
                                             "running on this bus?)")

    def request(self, head: bytes, body: bytes = b"", signed: bool = False) -> bytes:
        return self.send(self.build(head, body, signed))

    def seed(self) -> bytes:
        return self.request(bytes([gp.SID_SECURITY, 0x01]))[:gp.SEED_LEN]

    def read(self, did: int) -> bytes:
        return self.request(bytes([gp.SID_READ]) + did.to_bytes(2, "big"))

    def show(self) -> dict[str, Any]:
        info = json.loads(self.read(gp.DID_INFO))
        info["answer_authenticated"] = self.key is not None
        return info

    def active_set(self) -> dict[str, Any]:
        return json.loads(gp.unpack_gains(self.read(gp.DID_GAINS)))

    def write(self, payload: bytes) -> str:
        """Download ``payload`` (a packed gain set) in blocks; the id of the staged set.

        A block the controller got changed (CRC) or never answered is sent again, up to
        BLOCK_TRIES times: a foreign frame on the bus costs one block (``resent``)."""
        digest = hashlib.sha256(payload).digest()
        self.request(bytes([gp.SID_DOWNLOAD]),
                     len(payload).to_bytes(4, "big") + digest, signed=True)
        for i, at in enumerate(range(0, len(payload), gp.BLOCK_BYTES)):
            block = payload[at:at + gp.BLOCK_BYTES]
            req = self.build(bytes([gp.SID_TRANSFER, (i + 1) & 0xFF]), gp.crc32(block) + block)
            for attempt in range(BLOCK_TRIES):
                try:
                    self.send(req, timeout_s=min(self.timeout, BLOCK_TIMEOUT_S))
                    break
                except TransferRefused as exc:
                    if exc.nrc not in ("transfer_data_suspended", "no_response") \
                            or attempt == BLOCK_TRIES - 1:
                        raise
                    self.resent += 1
        return self.request(bytes([gp.SID_EXIT])).decode()

    def routine(self, rid: int, set_id: str) -> dict[str, Any]:
        head = bytes([gp.SID_ROUTINE, 0x01]) + rid.to_bytes(2, "big")
        return json.loads(self.request(head, set_id.encode("ascii"), signed=True))

    def upload(self, doc: dict[str, Any]) -> dict[str, Any]:
        """Write, activate, read back; returns the activation (id, sample, previous_id).

        The read-back is the controller's own report of its active set (``show``): with
        the key, an authenticated answer, so it proves the set runs."""
        staged = self.write(gp.pack_gains(doc))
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
