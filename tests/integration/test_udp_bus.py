"""The udp_multicast bus on real sockets: its receive buffer, its own group only, the
kernel's filter by id, hop limit 0, and ddhcd's backends opened the python-can way."""

from __future__ import annotations

import can


def test_udp_multicast_gets_a_deep_receive_buffer():
    import socket

    from ddhcd_rt.wire.bus import open_bus

    with open_bus("udp_multicast:239.255.201.7") as bus:
        got = bus._multicast._socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    from pathlib import Path

    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    # Linux doubles the value it grants (bookkeeping) and caps the request at rmem_max
    assert got >= 2 * min(4 << 20, rmem_max)


def test_udp_multicast_buses_on_two_groups_do_not_hear_each_other():
    """python-can binds to the port on any address; without IP_MULTICAST_ALL off, Linux
    hands each socket every group joined on the host (the fault gateway's sides mixed)."""
    import can

    from ddhcd_rt.wire.bus import open_bus

    with (open_bus("udp_multicast:239.255.202.1") as a,
          open_bus("udp_multicast:239.255.202.2") as other,
          open_bus("udp_multicast:239.255.202.1") as same):
        a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        got = same.recv(timeout=5.0)
        assert got is not None and got.arbitration_id == 0x123
        # the datagram was delivered on the host (``same`` got it); the other group's
        # socket, read after that, has nothing
        assert other.recv(timeout=0) is None


def test_a_frame_of_another_group_queued_while_the_bus_opened_is_dropped(monkeypatch):
    """python-can binds and joins before ddhcd's backend turns IP_MULTICAST_ALL off and
    attaches its filter: a frame of another group on the port that arrives in between
    would sit in the queue and be read as this bus's first frame (another bus's, long
    stale). The backend drops what the socket queued while it opened."""
    import select

    from can.interfaces.udp_multicast import UdpMulticastBus

    from ddhcd_rt.wire.bus import open_bus

    orig = UdpMulticastBus.__init__
    other = open_bus("udp_multicast:239.255.204.2")
    queued = []

    def init(self, *a, **kw):
        orig(self, *a, **kw)
        # the window between python-can's bind and the backend's options: another
        # group's frame, until the kernel has queued it on this socket
        other.send(can.Message(arbitration_id=0x123, data=b"old", is_extended_id=False))
        queued.append(bool(select.select([self._multicast._socket], [], [], 5.0)[0]))

    monkeypatch.setattr(UdpMulticastBus, "__init__", init)
    try:
        bus = open_bus("udp_multicast:239.255.204.1")
        monkeypatch.undo()
        with bus, open_bus("udp_multicast:239.255.204.1") as tx:
            assert queued == [True]          # the frame was there while the bus opened
            tx.send(can.Message(arbitration_id=0x124, data=b"new", is_extended_id=False))
            got = bus.recv(timeout=5.0)
            assert got is not None and got.arbitration_id == 0x124, got
            assert bus.recv(timeout=0) is None
            assert bus.dropped_at_open == 1
    finally:
        other.shutdown()


def test_udp_multicast_filters_by_id_in_the_kernel():
    """A socket opened with receive ids queues only frames with those ids (a CAN
    controller's acceptance filter): a flood for another node costs it no read. Ids in
    each of msgpack's three encodings (fixint, uint8, uint16), a datagram that is not a
    python-can frame passes (python-can then reports it malformed), and the socket that
    asked for no filter still gets everything."""
    import select
    import socket

    import can

    from ddhcd_rt.wire.bus import MalformedFrame, filters_in_kernel, open_bus

    assert filters_in_kernel("udp_multicast:239.255.203.1")
    wanted = (0x05, 0x80, 0x101)
    with (open_bus("udp_multicast:239.255.203.1", receive_ids=wanted) as rx,
          open_bus("udp_multicast:239.255.203.1") as everything,
          open_bus("udp_multicast:239.255.203.1") as tx):
        ids = [0x06, 0x05, 0x81, 0x80, 0x102, 0x101, 0x700, 0x7F, 0x00]
        for i in ids * 3:
            tx.send(can.Message(arbitration_id=i, data=bytes([i & 0xFF]), is_extended_id=False))
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        port = rx._multicast._socket.getsockname()[1]
        junk.sendto(b"\x93not a frame", ("239.255.203.1", port))
        junk.close()
        last = can.Message(arbitration_id=0x101, data=b"end", is_extended_id=False)
        tx.send(last)
        sock = rx._multicast._socket
        # until the last frame is in the queue: every earlier datagram came before it
        data: list[bytes] = []
        while not any(b"\xc4\x03end" in d for d in data):  # msgpack bin 8 of 3 bytes
            assert select.select([sock], [], [], 5.0)[0], data
            data += _raw_queue(sock)
        # 3 of each wanted id, the junk datagram (passed: not python-can's layout), the end
        assert len(data) == 3 * len(wanted) + 2, data
        assert data.count(b"\x93not a frame") == 1
        # the unfiltered socket got all of them, and python-can unpacks what it can
        n, malformed = 0, 0
        while True:
            try:
                m = everything.recv(timeout=5.0 if n < len(ids) * 3 + 1 else 0)
            except MalformedFrame:
                malformed += 1
                continue
            if m is None:
                break
            n += 1
        assert (n, malformed) == (len(ids) * 3 + 1, 1)


def test_udp_multicast_stays_on_this_host(monkeypatch):
    """A udp_multicast bus has hop limit 0: its frames reach every socket of the group on
    this host and none goes out of a network interface (python-can's default, 1, sends
    each onto the LAN as well: on a virtual machine a transmit on its NIC per frame). A
    python-can configuration that sets ``hop_limit`` is followed (a bus across hosts),
    and its frames do go out: the counters this test reads see them."""
    import can

    from ddhcd_rt.wire.bus import open_bus

    monkeypatch.delenv("CAN_CONFIG", raising=False)
    n = 300
    with (open_bus("udp_multicast:239.255.204.1") as tx,
          open_bus("udp_multicast:239.255.204.1") as rx):
        monkeypatch.setenv("CAN_CONFIG", '{"hop_limit": 1}')
        with open_bus("udp_multicast:239.255.204.2") as across:
            assert _ttl(tx) == 0 and _ttl(across) == 1
            before = _nic_tx_packets()
            for i in range(n):
                tx.send(can.Message(arbitration_id=0x100, data=i.to_bytes(2, "little"),
                                    is_extended_id=False))
            got = [rx.recv(timeout=5.0) for _ in range(n)]
            try:
                # a marker that does go out, queued behind anything the n frames put in
                # the NIC's queue: once it is counted, they would have been
                across.send(can.Message(arbitration_id=0x101, data=b"", is_extended_id=False))
            except can.CanOperationError:
                routed = False  # no route out of this host: nothing could have left
                sent = _nic_tx_packets() - before
            else:
                routed = True
                sent = _counted(before + 1) - before
            assert [int.from_bytes(m.data, "little") for m in got if m is not None] == \
                list(range(n))
            assert sent < n // 2, f"{sent} packets left the host for {n} frames"
            if routed:
                before = _nic_tx_packets()
                for _ in range(n):
                    across.send(can.Message(arbitration_id=0x100, data=b"\x00",
                                            is_extended_id=False))
                assert _counted(before + n) - before >= n


def test_the_ddhcd_backends_are_python_can_interfaces():
    """The udp_multicast bus ddhcd opens is its registered python-can backend (the
    ``can.interface`` entry point): ``can.Bus`` opens it by name, with python-can's own
    filters; the --bus syntax stays python-can's."""
    from ddhcd_rt.wire.backends import FilteredUdpMulticastBus
    from ddhcd_rt.wire.bus import BACKENDS, open_bus

    assert set(BACKENDS.values()) <= can.interfaces.VALID_INTERFACES
    with open_bus("udp_multicast:239.255.201.9", receive_ids=(0x100,)) as bus:
        assert type(bus) is FilteredUdpMulticastBus and bus.filters[0]["can_id"] == 0x100
    with can.Bus(interface="ddhcd_udp_multicast", channel="239.255.201.9", fd=False) as bus:
        assert isinstance(bus, FilteredUdpMulticastBus) and bus.filters is None


def _raw_queue(sock) -> list[bytes]:
    """What waits in the socket's receive queue, read without python-can (no filter of
    its own): the datagrams the kernel let through."""
    import socket

    out = []
    while True:
        try:
            out.append(sock.recv(65536, socket.MSG_DONTWAIT))
        except BlockingIOError:
            return out


def _nic_tx_packets() -> int:
    """Packets sent by every interface but loopback (the kernel's counters)."""
    from pathlib import Path

    return sum(int((p / "statistics" / "tx_packets").read_text())
               for p in Path("/sys/class/net").iterdir() if p.name != "lo")


def _counted(at_least: int, timeout_s: float = 10.0) -> int:
    """The NICs' packet count once it reaches ``at_least`` (a packet is counted when its
    NIC has sent it, after it waited in the queue), or what it is at the timeout."""
    import time

    t_end = time.monotonic() + timeout_s
    while (got := _nic_tx_packets()) < at_least and time.monotonic() < t_end:
        time.sleep(1e-3)  # polling the counter for the condition
    return got


def _ttl(bus) -> int:
    import socket
    import struct

    raw = bus._multicast._socket.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 4)
    return struct.unpack("@I", raw)[0]
