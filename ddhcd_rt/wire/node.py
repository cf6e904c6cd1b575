"""What every node on the ddhcd bus does the same way: the base of the controller's node
(``runtime.node``) and the rig's (``plant_emulator.rig``), as python-can's ``BusABC``
owns ``recv`` and a backend writes ``_recv_internal``.

The base owns the process's lifecycle around the loop (SIGTERM, the warm-up before the
clock starts, READY to the supervisor, the garbage collector off inside the loop), the
receive path (E2E checks and counting; a malformed delivery is one rejected frame, a bus
error is reported to the node), the send path (a full transmit queue retried until the
frame's deadline, failures counted by cause) and the telemetry: the heartbeat and the
multiplexed INFO frame, whose groups 4-6 (rejected frames by class) are the same for
both. A node supplies its loop (``loop``), what it does with a frame (``on_frame``),
its heartbeat and INFO groups 0-3 (``status_signals``, ``info_signals``) and its summary.
"""

from __future__ import annotations

import gc
import logging
import select
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import can

from ddhcd_rt.core.rt import announce_ready, await_start
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import MalformedFrame, TxQueueFull, send_before
from ddhcd_rt.wire.protocol import AliveCounters, Codec, E2EReceiver

log = logging.getLogger(__name__)


class Node:
    """One node on one bus. ``status_id``/``info_id``: its heartbeat and INFO frames."""

    status_id: int
    info_id: int

    def __init__(self, bus: can.BusABC | Callable[[], can.BusABC], *,
                 accept_ids: tuple[int, ...], codec: Codec | None = None,
                 ready_fd: int | None = None, start_fd: int | None = None) -> None:
        # a bus, or how to open one: then ``run`` opens it after the warm-up (nothing
        # queues up while the node is not listening yet) and shuts it down at the end
        if isinstance(bus, can.BusABC):
            self.bus, self._open_bus = bus, None
        else:
            self.bus, self._open_bus = None, bus  # type: ignore[assignment]
        self.codec = codec or Codec()
        self.rx = E2EReceiver(self.codec, accept_ids)
        self.alive = AliveCounters()
        self.ready_fd = ready_fd
        self.start_fd = start_fd   # the loop waits for a go on it after READY (or none)
        self.send_errors: Counter[str] = Counter()   # frames given up, by cause
        self.tx_retries = 0                           # ENOBUFS retries that then got through
        self.error_frames = 0
        self._info_mux = 0
        self.info_groups = self.codec.info_groups(self.info_id)
        self._t_boot = time.monotonic()
        self._stop = False

    # -- lifecycle -------------------------------------------------------------------------
    def stop(self, *_: Any) -> None:
        self._stop = True

    def run(self) -> dict[str, Any]:
        """Warm up, open the bus (if given as a callable), say READY, wait for the go (with
        a ``start_fd``: none, and the loop does not run), run the loop with the collector
        off; the summary."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self.stop)
        self.warm_up()
        gc.collect()  # before the bus opens: nothing queues up while it runs
        if self._open_bus is not None:
            self.bus = self._open_bus()
        try:
            self.on_ready()
            announce_ready(self.ready_fd)  # the supervisor waits for this, not for a sleep
            go = self.start_fd is None or await_start(self.start_fd, lambda: self._stop)
            gc.disable()  # no collector pauses in the loop; the loop makes no reference cycles
            try:
                if go:
                    self.loop()
            finally:
                gc.enable()
                self.on_stop()
        finally:
            if self._open_bus is not None:
                self.bus.shutdown()
        return self.summary()

    def warm_up(self) -> None:
        """Work that must not land on the first deadline (lazy initialisation)."""

    def on_ready(self) -> None:
        """Called once warmed up, before READY goes out."""

    def on_stop(self) -> None:
        """Called when the loop ends, however it ends."""

    def loop(self) -> None:  # pragma: no cover - every node has one
        raise NotImplementedError

    def summary(self) -> dict[str, Any]:  # pragma: no cover
        raise NotImplementedError

    # -- receive ---------------------------------------------------------------------------
    def receive(self, timeout: float) -> can.Message | None:
        """The next message within ``timeout`` s, or None. Something that is not a frame
        is one rejection (``malformed``); a bus error goes to ``on_bus_error`` (the node
        decides: hold, count, poll); an error frame is counted."""
        try:
            msg = self.bus.recv(timeout=timeout)
        except MalformedFrame as exc:
            self.rx.malformed(str(exc))
            return None
        except can.CanError as exc:
            self.on_bus_error(exc, timeout)
            return None
        if msg is not None and msg.is_error_frame:
            self.error_frames += 1
            return None
        return msg

    def _fd(self) -> int:
        """The bus's file descriptor, or -1 for a bus without one (python-can's
        ``virtual``)."""
        try:
            return int(self.bus.fileno())
        except (NotImplementedError, AttributeError, OSError, TypeError):
            return -1

    @property
    def has_queue(self) -> bool:
        """Whether ``queued`` can tell: the bus has a file descriptor to poll."""
        return self._fd() >= 0

    def queued(self) -> bool:
        """Whether a frame waits in the receive queue now (the bus's file descriptor is
        readable). A bus without one (python-can's ``virtual``) says no. Unlike
        ``receive(0)``, which returns None also when the first queued frame is one the
        receive filters drop."""
        fd = self._fd()
        if fd < 0:
            return False
        return bool(select.select([fd], [], [], 0.0)[0])

    def on_bus_error(self, exc: can.CanError, timeout: float) -> None:
        """A receive failed (the bus went down): by default poll it, do not spin."""
        time.sleep(min(timeout, 0.05))

    # -- send ------------------------------------------------------------------------------
    def send(self, msg: can.Message, deadline: float = 0.0) -> bool:
        """Send; a full transmit queue is retried until ``deadline`` (monotonic s; 0: one
        attempt). A frame that cannot go is counted by cause and dropped; any other send
        error goes to ``on_send_error``. True if it went."""
        try:
            self.tx_retries += send_before(self.bus, msg, deadline)
        except TxQueueFull:
            self.send_errors["tx_queue_full"] += 1
            return False
        except can.CanError as exc:
            self.send_errors[type(exc).__name__] += 1
            self.on_send_error(exc)
            return False
        return True

    def on_send_error(self, exc: can.CanError) -> None:
        """A send failed for another reason than a full queue (the bus is down)."""

    # -- telemetry -------------------------------------------------------------------------
    def status_signals(self) -> dict[str, Any]:  # pragma: no cover
        """The heartbeat's signals (E2E fields are the base's)."""
        raise NotImplementedError

    def info_signals(self, mux: int) -> dict[str, Any]:  # pragma: no cover
        """INFO group ``mux`` (0..3) of this node."""
        raise NotImplementedError

    def heartbeat(self, signals: dict[str, Any] | None = None) -> None:
        """The status frame now: ``signals`` (default ``status_signals()``)."""
        sig = self.status_signals() if signals is None else signals
        self.send(self.codec.encode(self.status_id, sig, self.alive.next(self.status_id)))

    def info_frame(self) -> can.Message:
        """The next INFO frame, the next multiplexed group (monitoring only: no decision
        depends on it), not sent. Groups 4-6 are the rejected frames by class."""
        mux = self._info_mux
        self._info_mux = (mux + 1) % self.info_groups
        by_class = proto.reject_group(mux, self.rx.rejected)
        sig = by_class if by_class is not None else self.info_signals(mux)
        return self.codec.encode(self.info_id, {
            "Mux": mux, **self.codec.saturate(self.info_id, sig)})

    def info(self) -> None:
        """Send the next INFO frame (``info_frame``)."""
        self.send(self.info_frame())

    @property
    def uptime_s(self) -> int:
        return int(time.monotonic() - self._t_boot)
