"""Bus specs and the send path: a full transmit queue is retried until the frame's
deadline, then refused with a class of its own; other errors are not retried. The
udp_multicast bus on real sockets is in tests/integration/test_udp_bus.py."""

from __future__ import annotations

import errno
import time

import can
import pytest

from ddhcd_rt.wire.bus import BusSpecError, TxQueueFull, parse, send_before

MSG = can.Message(arbitration_id=0x80, data=bytes(8), is_extended_id=False)


def test_enobufs_is_retried_until_it_goes(fake_bus):
    bus = fake_bus(full_for=3)
    assert send_before(bus, MSG, time.monotonic() + 1.0) == 3
    assert bus.sent == [MSG] and bus.attempts == 4


def test_enobufs_past_the_deadline_is_refused_and_says_how_often_it_tried(fake_bus):
    bus = fake_bus(full_for=10**9)
    t0 = time.monotonic()
    with pytest.raises(TxQueueFull) as ei:
        send_before(bus, MSG, t0 + 0.01)
    assert ei.value.attempts == bus.attempts > 1
    assert ei.value.error_code == errno.ENOBUFS
    assert time.monotonic() - t0 < 0.5  # it gave up, it did not hang
    assert bus.sent == []


def test_one_attempt_without_a_deadline(fake_bus):
    bus = fake_bus(full_for=1)
    with pytest.raises(TxQueueFull):
        send_before(bus, MSG, 0.0)
    assert bus.attempts == 1


def test_other_errors_are_not_retried(fake_bus):
    bus = fake_bus(full_for=1, code=errno.ENETDOWN)
    with pytest.raises(can.CanOperationError) as ei:
        send_before(bus, MSG, time.monotonic() + 1.0)
    assert not isinstance(ei.value, TxQueueFull) and bus.attempts == 1


@pytest.mark.parametrize("spec", ["vcan0", ":vcan0", "socketcan:", ""])
def test_bus_spec_needs_interface_and_channel(spec):
    with pytest.raises(BusSpecError, match="INTERFACE:CHANNEL"):
        parse(spec)


def test_bus_spec_keeps_colons_in_the_channel():
    assert parse("udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173") == (
        "udp_multicast", "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173")


def test_a_controller_whose_send_finds_the_bus_down_holds(fake_bus, params, gains):
    """The socket reports a downed link on whichever call comes first; a failed send puts
    the controller in HOLD (bus_error) as a failed receive does. A full queue does not."""
    from ddhcd_rt.runtime.node import ControllerNode
    from ddhcd_rt.runtime.service import make_controller
    from ddhcd_rt.wire import protocol as P

    g = gains
    for code, state, reason, counted in ((errno.ENETDOWN, "HOLD", "bus_error",
                                          "CanOperationError"),
                                         (errno.ENOBUFS, "RUN", "none", "tx_queue_full")):
        bus = fake_bus(full_for=10**9, code=code)
        node = ControllerNode(make_controller(params, g, None), bus, hil=params.hil,
                              sample_period_s=0.002)
        node.sup.set(P.State.RUN, P.Reason.none, 0)
        node.heartbeat()
        bus.shutdown()
        assert (node.state.name, node.reason.name) == (state, reason)
        assert node.send_errors == {counted: 1}










def test_the_acceptance_filter_reads_python_cans_own_packing():
    """The layout the filter reads comes from python-can's packer (not typed in): the id
    at a fixed offset, after the timestamp's float64 and the key."""
    from ddhcd_rt.wire import udpfilter

    at, runs = udpfilter._layout()
    assert runs[1][1] == b"\xaearbitration_id" and at == runs[1][0] + 15
    assert len(udpfilter.program(range(10))) < 4096  # the kernel's BPF_MAXINSNS










