"""ddhcd's two python-can backends, registered the python-can way (the ``can.interface``
entry points in pyproject.toml) and opened by ``wire.bus.open_bus`` for ``--bus
socketcan:CHANNEL`` and ``--bus udp_multicast:GROUP`` (the syntax stays python-can's):

- ``ddhcd_socketcan``: python-can's SocketCAN bus, every received frame also checked
  against the filters in Python. python-can binds the socket before it sets the kernel
  filter, so a frame that came in between can sit unfiltered in the receive queue; the
  check costs ~1 us a frame. Error frames always pass (the node counts them).
- ``ddhcd_udp_multicast``: python-can's udp_multicast bus with what a CAN controller
  has and the plain bus lacks: a kernel acceptance filter by id (``wire.udpfilter``:
  a frame for another node is dropped before this socket queues it; python-can's check
  by id stays behind it), a 4 MiB receive buffer, IP_MULTICAST_ALL off (and what the
  socket queued before it was: other groups' frames, dropped), and a datagram
  that is not a frame raised as ``MalformedFrame`` (one rejected frame), not as the
  error a bus that is down raises.
"""

from __future__ import annotations

import logging
import socket
from typing import Any

import can
from can.interfaces.socketcan import SocketcanBus
from can.interfaces.udp_multicast import UdpMulticastBus

from ddhcd_rt.wire import udpfilter
from ddhcd_rt.wire.bus import MalformedFrame

log = logging.getLogger(__name__)

UDP_RCVBUF = 4 << 20  # bytes; Linux caps it at net.core.rmem_max (4 MiB on Debian)
IP_MULTICAST_ALL = 49  # linux/in.h
SO_DETACH_FILTER = 27  # asm-generic/socket.h


class CheckedSocketcanBus(SocketcanBus):
    """python-can's SocketcanBus; each received frame is checked against the filters in
    Python too (``BusABC.recv``), error frames excepted."""

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg, _ = super()._recv_internal(timeout)
        return msg, msg is not None and msg.is_error_frame


class FilteredUdpMulticastBus(UdpMulticastBus):
    """python-can's UdpMulticastBus with a kernel filter by id, a large receive buffer,
    only its own group delivered, and malformed datagrams told apart."""

    def __init__(self, channel: str, port: int = 43113, hop_limit: int = 1,
                 receive_own_messages: bool = False, fd: bool = True, **kwargs: Any) -> None:
        super().__init__(channel, port, hop_limit, receive_own_messages, fd, **kwargs)
        sock = self._socket
        # every socket of a group receives every frame of the bus its filter passes; the
        # default 208 kB holds about 300 datagrams, which a lock-step loop fills in 30 ms
        # while a reader is descheduled
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF)
        # python-can binds to the port on any address, and Linux then delivers every group
        # any socket of the host joined on that port: two buses on different groups would
        # hear each other
        sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        self._apply_filters(self._filters)  # BusABC set them before the socket existed
        #: datagrams queued before the options above were set, dropped unread: between
        #: python-can's bind and IP_MULTICAST_ALL off the socket took every group's
        #: frames on its port (another bus's, stale by the time this one reads them)
        self.dropped_at_open = self._drain()

    def _drain(self) -> int:
        """Drop what waits in the socket's receive queue now; how many datagrams."""
        sock, n = self._socket, 0
        while sock is not None:
            try:
                sock.recv(65536, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            n += 1
        return n

    @property
    def _socket(self) -> socket.socket | None:
        return getattr(getattr(self, "_multicast", None), "_socket", None)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """The kernel filter for the standard ids the filters name exactly (mask 0x7FF);
        other filters are python-can's check alone (the kernel filter then passes all)."""
        sock = self._socket
        if sock is None:
            return
        ids = [f["can_id"] for f in filters or ()
               if f.get("can_mask") == 0x7FF and not f.get("extended", False)]
        exact = filters is not None and len(ids) == len(filters)
        try:
            if exact:
                udpfilter.attach(sock, ids)
            else:
                sock.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
        except (OSError, ValueError) as exc:
            if exact:  # python-can's checks by id still hold
                log.warning("udp_multicast: no kernel filter by id on this socket (%s): "
                            "every frame of the bus is read and filtered in Python", exc)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return super()._recv_internal(timeout)
        except can.CanOperationError as exc:
            if exc.__cause__ is not None and "unpack" in str(exc):
                raise MalformedFrame(f"not a CAN frame: {exc.__cause__!r}"[:200]) from None
            raise
