"""The controller's side of the gain transfer: an ISO-TP server (can-isotp) that runs in
its own thread beside the control loop.

The loop hands it the GAIN_REQ frames it receives (``feed``) and never waits for it. A
write is checked here, off the loop: the MAC, the payload, then every check of
``gains.validate`` and ``gains.check_model`` (schema, version, shapes, finite numbers,
fingerprint, the closed loop with the controller's own design model stable). Activation
persists the set first (atomic, the old one kept as previous), then asks the loop to swap
at its next sample boundary (``ControllerNode.request_swap``) and answers with the sample
from which the new set decides. Every refusal is answered with its reason and counted.
"""

from __future__ import annotations

import hmac
import json
import os
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import can
import isotp

from . import gainproto as gp
from .bus import send_before
from .gains import GainError, GainSet
from .gainstore import GainStore

SEED_LIFETIME_S = 30.0


class GainService:
    def __init__(self, bus: can.BusABC, *, key: bytes | None, key_problem: str,
                 store: GainStore | None, check: Callable[[bytes], GainSet],
                 swap: Callable[[GainSet, str], int], active: Callable[[], GainSet],
                 source: str, switches: list[dict[str, Any]] | None = None,
                 log: Callable[[str], None] = print) -> None:
        self.bus = bus
        self.key, self.key_problem = key, key_problem
        self.store = store
        self.check = check          # JSON bytes -> GainSet, raises GainError
        self.swap = swap            # (gain set, source) -> first sample decided with it
        self.active = active        # the running gain set
        self.source = source        # where the running set came from
        self.previous_id: str | None = None
        self.log = log
        self.frames: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.staged: GainSet | None = None
        self.seed: bytes | None = None
        self.seed_t = 0.0
        self.refused: Counter[str] = Counter()
        self.transfer_errors: Counter[str] = Counter()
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
    def feed(self, msg: can.Message) -> None:
        """Called by the loop for each GAIN_REQ frame: queue it, return at once."""
        self.frames.put(msg)

    def _rx(self, timeout: float) -> isotp.CanMessage | None:
        try:
            m = self.frames.get(timeout=timeout)
        except queue.Empty:
            return None
        return isotp.CanMessage(arbitration_id=m.arbitration_id, data=bytes(m.data),
                                dlc=len(m.data), extended_id=m.is_extended_id)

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
        self.log(f"ddhcd: gain transfer: {kind} ({exc})")

    # -- the server thread -------------------------------------------------------------------
    def start(self) -> None:
        # the loop thread must get the GIL back within 0.1 ms when this thread is busy
        # (JSON, numpy): CPython's default hand-over interval is 5 ms, over two deadlines
        sys.setswitchinterval(1e-4)
        self.stack.start()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.stack.stop()

    def _serve(self) -> None:
        while not self._stop.is_set():
            req = self.stack.recv(block=True, timeout=0.2)
            if req is None:
                continue
            try:
                resp = self.handle(bytes(req))
            except Exception as exc:  # noqa: BLE001 - a request must never kill the server
                resp = gp.negative(req[0] if req else 0, "general_programming_failure",
                                   f"internal error: {type(exc).__name__}: {exc}")
            if resp[0] == gp.NEGATIVE:
                nrc = gp.NRC_NAME.get(resp[2], "?")
                self.refused[nrc] += 1
                self.last_refusal = f"{nrc}: {resp[3:].decode('utf-8', 'replace')}"
                self.log(f"ddhcd: gain request refused: {self.last_refusal}")
            self.stack.send(resp)

    # -- the services ------------------------------------------------------------------------
    def handle(self, req: bytes) -> bytes:
        if not req:
            return gp.negative(0, "incorrect_length", "empty request")
        sid = req[0]
        if sid == gp.SID_SECURITY:
            return self._seed(req)
        if sid == gp.SID_READ:
            return self._read(req)
        if sid == gp.SID_WRITE:
            return self._write(req)
        if sid == gp.SID_ROUTINE:
            return self._routine(req)
        return gp.negative(sid, "service_not_supported", f"service 0x{sid:02x} unknown")

    def _seed(self, req: bytes) -> bytes:
        if req[1:] != b"\x01":
            return gp.negative(req[0], "incorrect_length", "expected 27 01 (request seed)")
        if self.key is None:
            return gp.negative(req[0], "security_access_denied",
                               f"this controller has no usable key ({self.key_problem}): "
                               "it refuses all uploads")
        self.seed, self.seed_t = os.urandom(gp.SEED_LEN), time.monotonic()
        return bytes([gp.SID_SECURITY + 0x40, 0x01]) + self.seed

    def _authentic(self, head: bytes, tag: bytes, body: bytes) -> tuple[str, str] | None:
        """None if the MAC is right for the current seed, else (NRC, reason). The seed is
        used up either way."""
        if self.key is None:
            return ("security_access_denied",
                    f"this controller has no usable key ({self.key_problem})")
        seed, self.seed = self.seed, None
        if seed is None or time.monotonic() - self.seed_t > SEED_LIFETIME_S:
            return "request_sequence_error", "no fresh seed: request one (27 01) first"
        if not hmac.compare_digest(tag, gp.mac(self.key, seed, head, body)):
            return ("invalid_key",
                    "authentication failed: wrong key, or the payload was changed on the way")
        return None

    def info(self) -> dict[str, Any]:
        g = self.active()
        return {"active_id": g.id, "source": self.source, "previous_id": self.previous_id,
                "staged_id": self.staged.id if self.staged else None,
                "key": self.key is not None, "persisted": self.store is not None,
                "accepted": self.accepted, "refused": dict(self.refused),
                "transfer_errors": dict(self.transfer_errors),
                "last_refusal": self.last_refusal, "switches": self.switches[-5:]}

    def _read(self, req: bytes) -> bytes:
        if len(req) != 3:
            return gp.negative(req[0], "incorrect_length", "expected 22 DID(2)")
        did = int.from_bytes(req[1:3], "big")
        if did == gp.DID_INFO:
            body = json.dumps(self.info(), sort_keys=True).encode()
        elif did == gp.DID_GAINS:
            body = self._packed(self.active())
        else:
            return gp.negative(req[0], "request_out_of_range", f"no data identifier 0x{did:04x}")
        return bytes([gp.SID_READ + 0x40]) + req[1:3] + body

    def _packed(self, g: GainSet) -> bytes:
        """The wire form of a gain set, made once per set, not per read-back (serialising
        and compressing the default set takes 0.7 ms of this process's time)."""
        if self._packed_for[0] != g.id:
            self._packed_for = (g.id, gp.pack_gains(g.doc))
        return self._packed_for[1]

    def _write(self, req: bytes) -> bytes:
        sid = req[0]
        if len(req) < 3 + gp.MAC_LEN or int.from_bytes(req[1:3], "big") != gp.DID_GAINS:
            return gp.negative(sid, "incorrect_length", "expected 2E D1 02 MAC(32) payload")
        tag, body = req[3:3 + gp.MAC_LEN], req[3 + gp.MAC_LEN:]
        why = self._authentic(req[:3], tag, body)
        if why:
            return gp.negative(sid, *why)
        try:
            g = self.check(gp.unpack_gains(body))
        except (GainError, ValueError) as exc:
            return gp.negative(sid, "request_out_of_range", f"gain set refused: {exc}")
        self.staged = g
        self.log(f"ddhcd: gain set {g.id} passed every check; staged")
        return bytes([gp.SID_WRITE + 0x40]) + req[1:3] + g.id.encode()

    def _routine(self, req: bytes) -> bytes:
        sid = req[0]
        if len(req) != 4 + gp.MAC_LEN or req[1] != 0x01:
            return gp.negative(sid, "incorrect_length", "expected 31 01 RID(2) MAC(32)")
        rid = int.from_bytes(req[2:4], "big")
        if rid not in (gp.RID_ACTIVATE, gp.RID_ROLLBACK):
            return gp.negative(sid, "request_out_of_range", f"no routine 0x{rid:04x}")
        why = self._authentic(req[:4], req[4:], b"")
        if why:
            return gp.negative(sid, *why)
        if self.store is None:
            return gp.negative(sid, "conditions_not_correct",
                               "no state directory: a new set could not be persisted")
        current = self.active()
        if rid == gp.RID_ACTIVATE:
            if self.staged is None:
                return gp.negative(sid, "request_sequence_error", "nothing staged: write a "
                                                                  "gain set first")
            new, source = self.staged, "upload"
        else:
            raw = self.store.previous_bytes()
            if raw is None:
                return gp.negative(sid, "conditions_not_correct", "there is no previous set")
            try:
                new = self.check(raw)
            except (GainError, ValueError) as exc:
                return gp.negative(sid, "conditions_not_correct", f"previous set unusable: {exc}")
            source = "rollback"
        try:
            self.store.commit(new.doc, source, current=current.doc)
        except OSError as exc:
            return gp.negative(sid, "general_programming_failure",
                               f"could not persist the set: {exc}; the running set stays")
        k = self.swap(new, source)
        if k < 0:
            return gp.negative(sid, "conditions_not_correct",
                               f"the loop did not take set {new.id} at a sample boundary; "
                               f"{current.id} stays active (the new set is persisted and "
                               "becomes active at the next start)")
        self.previous_id, self.source, self.staged = current.id, source, None
        self.accepted += 1
        self.log(f"ddhcd: gain set {new.id} ({source}) decides from sample {k}; "
                 f"previous {current.id}")
        body = json.dumps({"id": new.id, "sample": k, "previous_id": current.id,
                           "source": source}).encode()
        return bytes([gp.SID_ROUTINE + 0x40]) + req[1:4] + body


def make_check(params: Any, running: GainSet) -> Callable[[bytes], GainSet]:
    """The upload check of a controller with ``params`` that runs ``running``: every check
    of ``gains.parse`` plus ``gains.check_model`` against its own design model."""
    from .design.dlti import build_model
    from .gains import check_model, parse

    fp, ts = params.fingerprint(), params.ddm.sample_period_s
    model = build_model(params, running.kind, running.timing, running.n_p == 6)
    check_model(running, model)

    def check(text: bytes) -> GainSet:
        g = parse(text, fp, ts)
        check_model(g, model)
        return g

    return check


def attach(node: Any, check: Callable[[bytes], GainSet], store: GainStore | None,
           key_file: str | None, source: str, log: Callable[[str], None] = print
           ) -> GainService:
    """A gain service for a ControllerNode, with the key from ``key_file`` (a key that
    cannot be used is said in the log, and uploads are refused with that reason)."""
    key, problem = None, "no key file configured"
    if key_file:
        try:
            key = gp.load_key(key_file)
        except gp.KeyFileError as exc:
            problem = str(exc)
    if key is None:
        log(f"ddhcd: gain uploads refused: {problem}")
    node.service = GainService(node.bus, key=key, key_problem=problem, store=store,
                               check=check, swap=node.request_swap, active=lambda: node.ctl.g,
                               source=source, switches=node.gain_switches, log=log)
    return node.service
