"""The tool's side of the gain transfer (``ddhcd gains ...``): requests over ISO-TP to a
running controller, answers checked, refusals raised with the controller's reason."""

from __future__ import annotations

import json
from typing import Any

import isotp

from . import gainproto as gp
from .bus import open_bus
from .protocol import GAIN_RESP


class GainClient:
    """One tool on one bus: ``with GainClient("socketcan:can0") as c: c.show()``."""

    def __init__(self, bus_spec: str, timeout_s: float = 15.0) -> None:
        self.timeout = timeout_s
        self.bus = open_bus(bus_spec, receive_ids=(GAIN_RESP,))
        self.stack = isotp.CanStack(self.bus, address=gp.tool_address(),
                                    params=dict(gp.ISOTP_PARAMS), read_timeout=0.02)
        self.stack.start()

    def __enter__(self) -> GainClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.stack.stop()
        self.bus.shutdown()

    def request(self, req: bytes) -> bytes:
        self.stack.send(req)
        return gp.check_response(req, self.stack.recv(block=True, timeout=self.timeout))

    def seed(self) -> bytes:
        r = self.request(bytes([gp.SID_SECURITY, 0x01]))
        return r[1:1 + gp.SEED_LEN]

    def read(self, did: int) -> bytes:
        return self.request(bytes([gp.SID_READ]) + did.to_bytes(2, "big"))[2:]

    def show(self) -> dict[str, Any]:
        return json.loads(self.read(gp.DID_INFO))

    def active_set(self) -> dict[str, Any]:
        return json.loads(gp.unpack_gains(self.read(gp.DID_GAINS)))

    def write(self, payload: bytes, key: bytes) -> str:
        head = bytes([gp.SID_WRITE]) + gp.DID_GAINS.to_bytes(2, "big")
        tag = gp.mac(key, self.seed(), head, payload)
        return self.request(head + tag + payload)[2:].decode()

    def routine(self, rid: int, key: bytes) -> dict[str, Any]:
        head = bytes([gp.SID_ROUTINE, 0x01]) + rid.to_bytes(2, "big")
        return json.loads(self.request(head + gp.mac(key, self.seed(), head))[3:])

    def upload(self, doc: dict[str, Any], key: bytes) -> dict[str, Any]:
        """Write, activate, read back; returns the activation (id, sample, previous_id)."""
        staged = self.write(gp.pack_gains(doc), key)
        done = self.routine(gp.RID_ACTIVATE, key)
        back = self.active_set()
        if back.get("id") != staged or done["id"] != staged:
            raise gp.Refused("read_back", f"read back {back.get('id')!r}, expected {staged!r}")
        return done

    def rollback(self, key: bytes) -> dict[str, Any]:
        return self.routine(gp.RID_ROLLBACK, key)
