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


#: the python-can interface (``can.interface`` entry point) each ``--bus`` interface opens
BACKENDS = {"socketcan": "ddhcd_socketcan", "udp_multicast": "ddhcd_udp_multicast"}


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


#: python-can keyword arguments for every bus this process opens (``--bus-option``)
_BUS_OPTIONS: dict[str, object] = {}

#: what ddhcd itself sets and an option may not change
_OWN = frozenset({"interface", "channel", "can_filters"})


def set_bus_options(options: dict[str, object]) -> None:
    """Keyword arguments (``bitrate=1000000``, ...) that ``open_bus`` hands to python-can's
    interface for every bus of this process (``--bus-option``)."""
    bad = set(options) & _OWN
    if bad:
        raise BusError(f"--bus-option {', '.join(sorted(bad))}: set by --bus and ddhcd "
                       "itself, not an option")
    _BUS_OPTIONS.clear()
    _BUS_OPTIONS.update(options)


def open_bus(spec: str, receive_ids: tuple[int, ...] | None = None) -> can.BusABC:
    """Open a bus; on socketcan and udp_multicast the kernel filters to ``receive_ids``
    (standard ids), and python-can checks every frame against them too (ddhcd's
    backends of ``wire.backends``: socketcan and udp_multicast open as ``BACKENDS``
    names them); on socketcan error frames are reported (python-can's SocketcanBus sets
    CAN_RAW_ERR_FILTER to all classes by default and delivers them as is_error_frame
    messages)."""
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
    kw.update(_BUS_OPTIONS)
    try:
        return can.Bus(interface=BACKENDS.get(interface, interface), channel=channel,
                       can_filters=filters, **kw)
    except (OSError, can.CanError, ValueError, TypeError) as exc:
        raise BusError(f"cannot open {spec}: {_why(interface, exc)}") from None
    except (ImportError, NameError, AttributeError) as exc:
        # a vendor interface whose driver library is missing: python-can's kvaser, for
        # one, fails on a name its absent library would have defined
        raise BusError(f"cannot open {spec}: python-can's {interface} interface could not "
                       f"load its driver (is the vendor's library installed?): "
                       f"{type(exc).__name__}: {exc}") from None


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
