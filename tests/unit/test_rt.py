"""The loop's real-time settings (``core.rt``): the CPU wake-up latency request (PM QoS)
is held for the process's life, replaced by a new one, refused values raise, and a
device the process may not open is reported, not fatal."""

from __future__ import annotations

import os
import struct

import pytest

from ddhcd_rt.core import rt


@pytest.fixture(autouse=True)
def _no_request_left():
    yield
    for fd in rt._latency_fd:
        os.close(fd)
    rt._latency_fd.clear()


def test_the_request_is_written_and_held_open(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    assert rt.hold_cpu_latency(0, str(dev)) == "CPU wake-up latency <= 0 us"
    assert struct.unpack("i", dev.read_bytes()) == (0,)
    (fd,) = rt._latency_fd
    os.fstat(fd)  # still open: closing it would end the request
    # a second request replaces the first (one per process)
    assert rt.hold_cpu_latency(20, str(dev)).endswith("<= 20 us")
    assert rt._latency_fd != [fd] and len(rt._latency_fd) == 1
    with pytest.raises(OSError):
        os.fstat(fd)


def test_a_device_it_may_not_open_is_reported(tmp_path):
    got = rt.hold_cpu_latency(0, str(tmp_path / "missing"))
    assert got.startswith("CPU latency not limited") and "No such file" in got
    assert rt._latency_fd == []
    with pytest.raises(ValueError, match=">= 0"):
        rt.hold_cpu_latency(-1, str(tmp_path / "missing"))




def test_one_cpus_limit_is_written_and_put_back(tmp_path):
    f = tmp_path / "cpu{cpu}_resume_latency_us"
    (tmp_path / "cpu1_resume_latency_us").write_text("0\n")   # the file's "no limit"
    assert rt.hold_cpu_resume_latency(1, 0, str(f)) == "CPU 1 wake-up latency <= 0 us"
    assert (tmp_path / "cpu1_resume_latency_us").read_text() == "n/a"   # poll, never halt
    assert rt.hold_cpu_resume_latency(1, 5, str(f)).endswith("<= 5 us")
    assert (tmp_path / "cpu1_resume_latency_us").read_text() == "5"
    rt.release_cpu_resume_latency()   # what atexit does: the value from before the first
    assert (tmp_path / "cpu1_resume_latency_us").read_text() == "0"
    got = rt.hold_cpu_resume_latency(7, 0, str(f))
    assert got.startswith("CPU 7 latency not limited") and rt._restore == {}
    with pytest.raises(ValueError):
        rt.hold_cpu_resume_latency(1, -5, str(f))


def test_a_parent_holds_it_for_a_block_and_puts_it_back_however_the_block_ends(tmp_path):
    f = tmp_path / "cpu{cpu}_resume_latency_us"
    (tmp_path / "cpu1_resume_latency_us").write_text("0\n")
    with pytest.raises(RuntimeError), rt.cpu_latency_held(1, 0, str(f)) as got:
        assert got == "CPU 1 wake-up latency <= 0 us"
        assert (tmp_path / "cpu1_resume_latency_us").read_text() == "n/a"
        raise RuntimeError("the run failed")
    assert (tmp_path / "cpu1_resume_latency_us").read_text() == "0"


@pytest.mark.parametrize(("given", "go"), [(b"\n", True), (None, False)])
def test_the_loop_starts_on_its_go_and_not_when_the_supervisor_closes(given, go):
    """``await_start``: a byte on the descriptor is the go; the descriptor closed without
    one (the supervisor went away) is none. Either way the descriptor is closed."""
    r, w = os.pipe()
    if given is not None:
        os.write(w, given)
    os.close(w)
    assert rt.await_start(r, lambda: False) is go
    with pytest.raises(OSError):
        os.fstat(r)


def test_a_stop_while_waiting_for_the_go_ends_the_wait():
    """No go yet and the node told to stop (a SIGTERM sets its flag): no start."""
    r, w = os.pipe()
    asked = []

    def stopped():
        asked.append(1)
        return len(asked) > 2

    assert rt.await_start(r, stopped, poll_s=0.001) is False
    assert len(asked) == 3
    os.close(w)
