"""The gain service's transport: ISO-TP (can-isotp) on GAIN_REQ/GAIN_RESP, with the
limits that keep a flood of frames from costing the control loop anything: frames beyond
the rate a transfer can have are dropped and counted (``TokenBucket``, by the frames'
arrival), the guard (``gain_transfer.IsoTpGuard``) drops what cannot belong to the
transfer in progress, and every ISO-TP error is counted and logged at a bounded rate.
Each complete request goes to ``handler`` (``GainService.answer``) in the service's own
thread; its answer goes back over ISO-TP.

On a bus whose kernel filters by id the transport has a socket of its own (GAIN_REQ
only); on one without (python-can's ``virtual``, udp_multicast) it is ``shared``: the
loop hands it the GAIN_REQ frames it receives (``feed``, never blocking) and answers go
out on the loop's bus.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable

import can
import isotp

from ddhcd_rt.runtime.gain_service import RateLimitedLog
from ddhcd_rt.wire import gain_transfer as gp
from ddhcd_rt.wire.bus import MalformedFrame, received_at, send_before

log = logging.getLogger(__name__)

RATE_FRAMES_S = 2000.0      # GAIN_REQ frames/s the loop hands on (ISO-TP at STmin 1 ms
RATE_BURST = 64             #  sends <= 1000/s); a flood beyond is dropped and counted
INBOX = 256                 # GAIN_REQ frames the loop may have handed on, not yet read

# can-isotp logs every protocol error as a warning: a flood of stray frames would write
# thousands of lines (journald then drops the state-change lines too). They are counted
# here (transfer_errors) and logged at the rate above.
logging.getLogger("isotp").setLevel(logging.CRITICAL)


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


class IsoTpTransport:
    """ISO-TP for one gain service: ``bus`` its own socket (``own_bus``: opened for it,
    shut down with it), or None and ``shared``; ``handler``: request bytes -> response
    bytes or None (not answered); ``on_error``: told each ISO-TP error."""

    def __init__(self, bus: can.BusABC | None, handler: Callable[[bytes], bytes | None], *,
                 rate_frames_s: float = RATE_FRAMES_S, own_bus: bool = False,
                 shared: bool = False, on_error: Callable[[str], None] | None = None
                 ) -> None:
        self.bus = bus
        self.handler = handler
        self.on_error = on_error   # each ISO-TP error, said (the service's last refusal)
        self.own_bus = own_bus
        self.shared = shared
        self._inbox: queue.Queue[can.Message] = queue.Queue(maxsize=INBOX)
        self.limited = RateLimitedLog(logger=log)
        self.bucket = TokenBucket(rate_frames_s, RATE_BURST)
        self.guard = gp.IsoTpGuard()
        self.transfer_errors: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()   # frames not handed on: rate, queue, stray
        self._stop = threading.Event()
        self.stack = isotp.TransportLayer(rxfn=self._rx, txfn=self._tx,
                                          address=gp.controller_address(),
                                          error_handler=self._isotp_error,
                                          params=dict(gp.CONTROLLER_ISOTP), read_timeout=0.05)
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
        if self.guard.admit(data, received_at(m)):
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
        if self.on_error is not None:
            self.on_error(f"{kind}: {exc}")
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
            resp = self.handler(bytes(req))
            if resp is not None:
                self.stack.send(resp)
