"""``ddhcd plot``: a recorded run in any of python-can's log formats, decoded by the DBC
into the figure's series; the values are the ones that were sent."""

from __future__ import annotations

import math

import can
import pytest

from ddhcd_rt.cli import main
from ddhcd_rt.core.timing import IDLE, PUMP
from ddhcd_rt.ops.plot import plot_run, read_run
from ddhcd_rt.wire import protocol as P

pytest.importorskip("matplotlib")


def _record(path, n=50):
    """n samples of a made-up run, 2 ms apart: position 100 + k/10 mm, reference 100 mm."""
    c, a = P.Codec(), P.AliveCounters()
    with can.Logger(str(path)) as logger:
        for k in range(n):
            t = 1000.0 + k * 0.002
            frames = [c.shaft(k, 0.1 * k, 157.0, a.next(P.SHAFT)),
                      c.pressure(k, 47e5, 40e5 + 1e4 * k, a.next(P.PRESSURE)),
                      c.position(k, 0.1 + k * 1e-4, a.next(P.POSITION),
                                 (PUMP if k % 2 else IDLE, IDLE, "planned" if k % 5 == 0
                                  else "fresh", 1 if k % 5 == 0 else 0)),
                      c.ctrl_log(k + 1, 0.3, -0.1, 0.1, 0.0)]
            for m in frames:
                m.timestamp = t
                logger.on_message_received(m)
    return n


@pytest.mark.parametrize("suffix", [".asc", ".log", ".blf", ".mf4"])
def test_a_recorded_run_is_read_back_with_the_values_sent(tmp_path, suffix):
    n = _record(tmp_path / f"run{suffix}")
    run = read_run(tmp_path / f"run{suffix}")
    pos = run["/ddhcd/POSITION"]
    assert len(pos) == n and pos[0][0] == pytest.approx(0.0)
    assert pos[-1][0] == pytest.approx((n - 1) * 0.002, abs=1e-5)  # s from the first frame
    assert [m["Position"] for _, m in pos] == pytest.approx([100 + k / 10 for k in range(n)],
                                                            abs=0.01)
    track = run["/ddhcd/tracking"]
    assert len(track) == n
    assert all(math.isclose(m["error_mm"], m["sample"] / 10, abs_tol=0.01) for _, m in track)
    sources = [m["source"] for _, m in run["/ddhcd/applied"]]
    assert sources.count("planned") == len([k for k in range(n) if k % 5 == 0])


def test_the_cli_draws_the_figure_and_says_how_many_points(tmp_path, capsys):
    _record(tmp_path / "run.asc")
    assert main(["plot", str(tmp_path / "run.asc"), "--out", str(tmp_path / "run.svg"),
                 "--json"]) == 0
    assert '"position": 50' in capsys.readouterr().out
    assert (tmp_path / "run.svg").read_text().lstrip().startswith("<?xml")
    counts = plot_run(tmp_path / "run.asc", tmp_path / "run.png")
    assert counts["tracking"] == 50
    assert (tmp_path / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_hold_of_a_few_samples_is_drawn_from_its_own_status_frames(tmp_path):
    """The controller sends CTRL_STATUS at every change: a HOLD of 3 samples between two
    heartbeats is one span, from its frame to the next RUN, with its reason; a hold
    the recording ends in reaches its last frame, unless it is the shutdown's."""
    from ddhcd_rt.ops.plot import hold_spans

    c, a = P.Codec(), P.AliveCounters()
    path = tmp_path / "run.blf"

    def status(state, reason):
        return c.encode(P.CTRL_STATUS, {"State": P.STATE[state], "Reason": P.REASON[reason],
                                        "Rejected": 0, "DeadlineMisses": 0, "GainsId": 0},
                        a.next(P.CTRL_STATUS))

    with can.Logger(str(path)) as logger:
        for k in range(60):
            frames = [c.shaft(k, 0.1 * k, 157.0, a.next(P.SHAFT))]
            if k == 0:
                frames.append(status("RUN", "none"))        # the heartbeat
            if k == 20:
                frames.append(status("HOLD", "late_sample"))
            if k == 23:
                frames.append(status("RUN", "none"))
            if k == 50:
                frames.append(status("RUN", "none"))         # the next heartbeat
            if k == 59:
                frames.append(status("HOLD", "shutdown"))
            for m in frames:
                m.timestamp = 1000.0 + k * 0.002
                logger.on_message_received(m)
    run = read_run(path)
    spans = hold_spans(run["/ddhcd/CTRL_STATUS"])
    assert len(spans) == 1
    t0, t1, why = spans[0]
    assert (t0, t1, why) == (pytest.approx(0.040), pytest.approx(0.046), "late_sample")
    assert plot_run(path, tmp_path / "run.png")["holds"] == 1
    st = run["/ddhcd/CTRL_STATUS"][:-1]   # the recording ends in a hold: up to its end
    timeout = {"State": P.STATE["HOLD"], "Reason": P.REASON["sample_timeout"],
               "Reason_name": "sample_timeout"}   # as the decoder gives them
    st += [(0.2, timeout), (0.3, timeout)]
    assert hold_spans(st)[-1] == (0.2, 0.3, "sample_timeout")


def test_a_file_that_is_no_can_log_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "x.txt").write_text("hello")
    assert main(["plot", str(tmp_path / "x.txt")]) == 2
    assert main(["plot", str(tmp_path / "missing.asc")]) == 2
    err = capsys.readouterr().err
    assert "cannot read it as a CAN log" in err and "no such file" in err


def test_the_batched_mf4_writer_writes_what_python_can_reads_back_in_order(tmp_path):
    """The loop's MF4 writer keeps frames and writes them in batches (flush_due after a
    command, and at stop); an error frame in between keeps its place. Every frame comes
    back from python-can's reader with its id, data, direction and time."""
    from ddhcd_rt.wire.mf4 import BatchedMF4Writer

    path = tmp_path / "run.mf4"
    w = BatchedMF4Writer(str(path), batch=16)
    sent = []
    for i in range(50):
        if i == 20:
            m = can.Message(is_error_frame=True, arbitration_id=0x20000004,
                            timestamp=1e9 + i * 0.002)
        else:
            m = can.Message(arbitration_id=0x100 + i % 7, data=bytes([i, 255 - i, i % 3]),
                            is_extended_id=False, is_rx=i % 2 == 0, timestamp=1e9 + i * 0.002)
        w.on_message_received(m)
        sent.append(m)
        w.flush_due()
        assert len(w._rows) < 16  # a full batch went to the file when it was due
    w.stop()
    back = list(can.LogReader(str(path)))
    assert len(back) == len(sent)
    for a, b in zip(sent, back, strict=True):
        assert b.is_error_frame == a.is_error_frame
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-5)
        if not a.is_error_frame:
            assert (b.arbitration_id, bytes(b.data), b.is_rx) == (a.arbitration_id,
                                                                 bytes(a.data), a.is_rx)


def test_an_mf4_record_without_asammdf_is_refused_with_the_extra_to_install(monkeypatch):
    import argparse

    from ddhcd_rt.config.args import log_file
    from ddhcd_rt.wire import mf4

    monkeypatch.setattr(mf4, "mf4_available", lambda: False)
    with pytest.raises(argparse.ArgumentTypeError, match=r"ddhcd\[mf4\]"):
        log_file("/tmp/run.mf4")
