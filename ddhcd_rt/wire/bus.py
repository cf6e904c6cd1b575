"""Buses the python-can way: ``INTERFACE:CHANNEL`` (``socketcan:vcan0``,
``udp_multicast:239.255.10.20``, ``virtual:ddhcd``). Nothing else in ddhcd knows which."""

from __future__ import annotations

import errno
import logging
import os
import random
import time

import can

from ddhcd_rt.core.errors import BusError

log = logging.getLogger(__name__)


class BusSpecError(BusError, ValueError):
    """A --bus argument that is not INTERFACE:CHANNEL."""


class MalformedFrame(can.CanOperationError):
    """A bus delivered something that is not a CAN frame (a udp_multicast datagram that is
    not a packed message). The receiver counts it as one rejected frame (``malformed``);
    the bus itself is fine."""


def parse(spec: str) -> tuple[str, str]:
    """``INTERFACE:CHANNEL`` -> (interface, channel); BusSpecError if it has another form
    or names an interface ddhcd does not open."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise BusSpecError(f"--bus {spec!r}: expected INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    if interface not in can.interfaces.VALID_INTERFACES:
        raise BusSpecError(f"--bus {spec!r}: python-can has no interface {interface!r} "
                           "(socketcan, udp_multicast, virtual, pcan, kvaser, ...)")
    if interface == "udp_multicast":
        import ipaddress

        try:
            ok = ipaddress.ip_address(channel).is_multicast
        except ValueError:
            ok = False
        if not ok:
            raise BusSpecError(f"--bus {spec!r}: udp_multicast needs a multicast group "
                               "address as its channel, e.g. udp_multicast:239.255.10.20")
    return interface, channel


def open_bus(spec: str, receive_ids: tuple[int, ...] | None = None) -> can.BusABC:
    """Open a bus; on socketcan and udp_multicast the kernel filters to ``receive_ids``
    (standard ids; udp_multicast: ``wire.udpfilter``); on socketcan error frames are
    reported (python-can's SocketcanBus sets CAN_RAW_ERR_FILTER to all
    classes by default and delivers them as is_error_frame messages).

    python-can binds the socket before it sets the kernel filter, so a frame that came in
    between can sit unfiltered in the receive queue: every frame is also checked against
    the filters in Python (python-can's own check, ~1 us); error frames always pass.
    """
    interface, channel = parse(spec)
    kw: dict = {}
    filters = None
    if receive_ids is not None:
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in receive_ids]
    if interface == "socketcan":
        kw["receive_own_messages"] = False
    if interface == "udp_multicast":
        kw["fd"] = False
        kw.update(multicast_scope(channel))
    try:
        bus = can.Bus(interface=interface, channel=channel, can_filters=filters, **kw)
    except (OSError, can.CanError, ValueError) as exc:
        raise BusError(f"cannot open {spec}: {_why(interface, exc)}") from None
    if interface == "socketcan" and filters is not None:
        _check_in_software(bus)
    if interface == "udp_multicast":
        _udp_socket_options(bus, receive_ids)
        _tolerate_malformed(bus)
    return bus


def multicast_scope(channel: str) -> dict[str, int]:
    """The hop limit of a udp_multicast bus: 0 (the frames stay on this host) unless the
    user's python-can configuration sets ``hop_limit`` (``CAN_CONFIG='{"hop_limit": 1}'``
    or ``hop_limit = 1`` in ``~/.canrc``: a bus across the hosts of one link).

    python-can's own default is 1: every frame then also goes out of the interface the
    group routes to (the default route's NIC) and onto the LAN. For two processes on one
    host that is nothing but cost: on a virtual machine each datagram is a transmit on the
    virtual NIC, and a ``sendto`` took 51 / 150 us (p50 / p99, after a 1.8 ms sleep)
    against 25 / 110 us at hop limit 0 (docs/protocol.md, "Buses"). The kernel loops a
    multicast datagram back to the host's sockets before it checks the hop limit, so the
    receivers on this host get it either way."""
    given = can.util.load_config(config={"interface": "udp_multicast", "channel": channel})
    return {} if "hop_limit" in given else {"hop_limit": 0}


def _why(interface: str, exc: BaseException) -> str:
    """The reason a bus did not open, in the words a user can act on."""
    if isinstance(exc, OSError) and exc.errno == errno.EAFNOSUPPORT:
        return ("this kernel has no SocketCAN (CONFIG_CAN); use udp_multicast:GROUP here, or "
                "run on a kernel with CAN (docs/operations.md, the vcan tier)")
    if isinstance(exc, OSError) and exc.errno == errno.ENODEV:
        return f"no such CAN interface ({exc.strerror}); ip link show type can lists them"
    return f"{type(exc).__name__}: {exc}"


def _tolerate_malformed(bus: can.BusABC) -> None:
    """python-can raises CanOperationError for a datagram it cannot unpack, the same error
    as for a bus that is down; raise MalformedFrame instead, so a receiver counts it as
    one rejected frame rather than holding for a bus outage."""
    recv_internal = bus._recv_internal

    def _recv_internal(timeout: float | None):  # type: ignore[no-untyped-def]
        try:
            return recv_internal(timeout)
        except can.CanOperationError as exc:
            if exc.__cause__ is not None and "unpack" in str(exc):
                raise MalformedFrame(f"not a CAN frame: {exc.__cause__!r}"[:200]) from None
            raise

    bus._recv_internal = _recv_internal  # type: ignore[method-assign]


def _check_in_software(bus: can.BusABC) -> None:
    """Make python-can check each received frame against the filters, as it does on
    interfaces without kernel filters (about 1 us a frame), error frames excepted."""
    match = bus._matches_filters
    bus._matches_filters = lambda msg: msg.is_error_frame or match(msg)  # type: ignore[method-assign]
    bus._is_filtered = False  # type: ignore[attr-defined]


UDP_RCVBUF = 4 << 20  # bytes; Linux caps it at net.core.rmem_max (4 MiB on Debian)


IP_MULTICAST_ALL = 49  # linux/in.h


def _udp_socket_options(bus: can.BusABC, receive_ids: tuple[int, ...] | None) -> None:
    """Three settings python-can does not make on its udp_multicast socket:

    - a 4 MiB receive buffer: every socket of a group receives every frame of the bus
      its filter passes; the default 208 kB holds about 300 datagrams, which a lock-step
      loop fills in 30 ms while a reader is descheduled;
    - IP_MULTICAST_ALL off: python-can binds to the port on any address, and Linux then
      delivers every group that any socket of the host joined on that port, so two buses
      on different groups heard each other (the fault gateway's two sides did);
    - with ``receive_ids``, a kernel acceptance filter by id (``wire.udpfilter``), as a
      CAN controller's: a frame for another node is dropped before this socket queues
      it, not unpacked in Python and dropped there (python-can's check stays behind)."""
    import socket

    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF)
    sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
    if receive_ids is not None:
        from ddhcd_rt.wire import udpfilter

        try:
            udpfilter.attach(sock, receive_ids)
        except (OSError, ValueError) as exc:  # python-can's checks by id still hold
            log.warning("udp_multicast: no kernel filter by id on this socket (%s): every "
                        "frame of the bus is read and filtered in Python", exc)


def received_age(msg: can.Message) -> float:
    """How long ago ``msg`` was received (s), from its receive timestamp (wall clock, as
    python-can's interfaces stamp it: the kernel's receive time on socketcan and
    udp_multicast); 0 without one."""
    return max(0.0, time.time() - msg.timestamp) if msg.timestamp else 0.0


def received_at(msg: can.Message) -> float:
    """When ``msg`` was received (monotonic s, which every process shares); now without
    a timestamp."""
    return time.monotonic() - received_age(msg)


def filters_in_kernel(spec: str) -> bool:
    """Whether the bus ``spec`` filters received frames in the kernel (SocketCAN's
    CAN_RAW_FILTER; on udp_multicast the acceptance filter of ``wire.udpfilter``): a
    socket then wakes only for its ids. python-can filters every other interface here in
    software, after each frame reached every socket."""
    return parse(spec)[0] in ("socketcan", "udp_multicast")


def vcan_available(name: str = "vcan0") -> bool:
    try:
        with open(f"/sys/class/net/{name}/operstate") as fh:
            return fh.read().strip() in ("up", "unknown")
    except OSError:
        return False


def default_bus() -> tuple[str, str]:
    """(spec, why): socketcan:vcan0 where it is up, else a private udp_multicast group."""
    if vcan_available():
        return "socketcan:vcan0", "vcan0 is up"
    group = f"239.255.{random.randint(0, 255)}.{random.randint(1, 254)}"
    return (f"udp_multicast:{group}",
            f"no vcan0 on this machine (pid {os.getpid()}): udp multicast on this host")


RETRY_S = 100e-6  # wait between attempts while the transmit queue is full


def send_before(bus: can.BusABC, msg: can.Message, deadline: float) -> int:
    """Send ``msg``; while the transmit queue is full (ENOBUFS: a qdisc at its limit, a
    controller's tx ring full) try again every 100 us until the monotonic ``deadline`` (s).

    Returns the number of ENOBUFS retries (0: sent at once). Raises ``can.CanError`` if
    the frame could not be sent by the deadline (``TxQueueFull``) or for any other error
    (a bus that is down), so the caller counts it and goes on in a safe state.
    """
    retries = 0
    while True:
        try:
            bus.send(msg)
            return retries
        except can.CanOperationError as exc:
            if exc.error_code != errno.ENOBUFS:
                raise
            if time.monotonic() + RETRY_S > deadline:
                raise TxQueueFull(retries + 1) from None
            retries += 1
            time.sleep(RETRY_S)


class TxQueueFull(can.CanOperationError):
    """The transmit queue stayed full until the frame's deadline."""

    def __init__(self, attempts: int) -> None:
        super().__init__(f"transmit queue full (ENOBUFS) for {attempts} attempts",
                         errno.ENOBUFS)
        self.attempts = attempts
