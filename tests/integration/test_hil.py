"""Hardware in the loop without hardware: the controller node and the rig node over
python-can's ``virtual`` bus in one process, and as two processes over ``udp_multicast``."""

from __future__ import annotations

import threading
import uuid

import can
import numpy as np
import pytest

from ddhcd_rt.ops.loopback import loopback
from ddhcd_rt.ops.simulate import simulate
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.bus import open_bus
from plant_emulator.rig import RigNode


def run_pair(params, gains, seconds=1.0, edit=None, record=None, fake_bus=None):
    # no digits at the end: python-can's BLF writer takes them as the channel number
    # (a 16-bit field; a random hex name ending in 65536 or more failed the .blf test)
    ch = f"ddhcd-{uuid.uuid4().hex[:8]}-bus"
    rig_bus = open_bus(f"virtual:{ch}")
    ctl_bus = open_bus(f"virtual:{ch}")
    if edit is not None:
        rig_bus = fake_bus(inner=rig_bus, edit=edit)
    rig = RigNode(params, rig_bus, realtime=False, duration_s=seconds, lockstep_timeout_s=2.0)
    node = ControllerNode(make_controller(params, gains, None), ctl_bus,
                          hil=params.hil, sample_period_s=params.ddm.sample_period_s,
                          end_after_silence_s=5.0,
                          timeout_samples=1000, record=record,
                          realtime=False)  # lock-step: no deadlines
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("ctl", node.run()))
    t.start()
    rig_summary = rig.run()
    # lock-step: the rig ended after the command for the sample after its last came (or
    # its wait for it ran out), so the controller has decided every sample it will; it
    # ends at its next turn (its 5 s of silence only back that up)
    node.stop()
    t.join(timeout=30)
    rig_bus.shutdown()
    ctl_bus.shutdown()
    return rig_summary, out["ctl"], node


@pytest.mark.offline   # lock-step: no node in real time
def test_virtual_loop_tracks_and_is_deterministic(params, gains):
    r1, c1, n1 = run_pair(params, gains, 1.5)
    r2, c2, n2 = run_pair(params, gains, 1.5)
    assert r1["samples"] == 750 and r1["missing_commands"] == 0 and r1["bad_commands"] == 0
    assert c1.rejected_frames == {} and r1["rejected_frames"] == {}
    assert c1.rms_position_error_m < 0.006
    # the platform over the loop is in the summary: the share of the CPUs' time the host
    # stole, from /proc/stat (which this Linux has)
    assert c1.steal_share is not None and 0.0 <= c1.steal_share <= 1.0
    assert n1.books.decisions == n2.books.decisions  # lock-step: the same decisions, every sample
    # and the same as the offline loop with the wire's quantisation
    off = simulate(params, gains, None, 1.5, start_sample=c1.first_run_sample, wire=True)
    hil = np.array([(m_p, m_r) for _, m_p, m_r in n1.books.decisions])
    k0 = c1.first_run_sample
    assert np.array_equal(hil[: 748 - k0], off.decisions[k0: 748].astype(int))


@pytest.mark.offline   # lock-step: no node in real time
def test_offline_quantisation_bound(params, gains):
    """Wire quantisation (0.01 bar, 5 um) changes the tracking error by under 5 %."""
    a = simulate(params, gains, None, 4.0, start_sample=2, wire=True)
    b = simulate(params, gains, None, 4.0, start_sample=2, wire=False)
    ra, rb = a.metrics["rms_position_error_run_m"], b.metrics["rms_position_error_run_m"]
    assert abs(ra - rb) / rb < 0.05


def _corrupt_pressure_of(samples):
    """A fault injector: the PRESSURE frame of each sample in ``samples`` fails its CRC."""
    codec, at = P.Codec(), [-1]

    def edit(msg, n):
        if msg.arbitration_id == P.SHAFT:
            at[0] = int(codec.decode(msg).signals["Sample"])
        if msg.arbitration_id == P.PRESSURE and at[0] in samples:
            data = bytearray(msg.data)
            data[3] ^= 0x04
            return [can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                                is_extended_id=False)]
        return [msg]
    return edit


@pytest.mark.offline   # lock-step: no node in real time
def test_bad_crc_is_counted_never_used_and_the_loop_recovers(params, gains, fake_bus):
    r, c, node = run_pair(params, gains, 1.0, edit=_corrupt_pressure_of({300}),
                          fake_bus=fake_bus)
    assert c.rejected_frames.get("bad_crc") == 1
    states = [(k, s, why) for k, s, why in c.transitions]
    hold = [t for t in states if t[1] == "HOLD"]
    assert hold and hold[0][2] in ("e2e_error", "incomplete_sample")
    assert 299 <= hold[0][0] <= 301
    resumed = [t for t in states if t[1] == "RUN" and t[0] > hold[0][0]]
    assert resumed and resumed[0][0] - hold[0][0] <= 5
    # the corrupted sample was never decided on: its command was the idle fallback
    decided = {k for k, _, _ in node.books.decisions}
    corrupted = 300
    assert corrupted in decided - {corrupted + 1} and corrupted + 1 not in decided
    assert r["missing_commands"] == 0  # the rig got a command for every sample


@pytest.mark.offline   # lock-step: no node in real time
def test_a_hold_the_law_tracked_resumes_where_it_was(params, gains, fake_bus):
    """Two samples given up (E2E), two holds: the law tracks the given-up sample on its
    prediction and each held sample on its measurement, and resumes from that state (its
    integral states kept, the first command asking for no displacement): the run tracks
    within 30 % of the same run without the faults, which a reset at each resume (the
    law's state thrown away) does not (docs/control.md, "Re-entry after a hold")."""
    _, clean, _ = run_pair(params, gains, 4.0)
    _, c, _ = run_pair(params, gains, 4.0, edit=_corrupt_pressure_of({800, 1500}),
                       fake_bus=fake_bus)
    assert c.rejected_frames.get("bad_crc") == 2
    assert c.holds == 2 and c.resumes_warm == 2 and c.resumes == 3   # the start is cold
    assert c.tracked >= 2 * (1 + params.hil.resume_samples)
    assert c.resume_u_max < 1e-9
    assert c.rms_position_error_m < 1.3 * clean.rms_position_error_m


@pytest.mark.offline   # lock-step: no node in real time
def test_foreign_frames_and_wrong_sample_are_rejected(params, gains, fake_bus):
    codec = P.Codec()

    def edit(msg, n):
        out = [msg]
        if n == 301:   # a foreign id and a wrong DLC on the bus
            out.append(can.Message(arbitration_id=0x333, data=b"\x01" * 8, is_extended_id=False))
            out.append(can.Message(arbitration_id=P.SHAFT, data=b"\x01" * 3, is_extended_id=False))
        if msg.arbitration_id == P.POSITION and msg.data[2] == 400 & 0xFF and n > 1100:
            d = codec.decode(msg)
            # a valid frame (good CRC, next counter) for the wrong sample
            out = [codec.position(d.signals["SampleLow"] + 7, 0.1, d.counter)]
        return out

    r, c, node = run_pair(params, gains, 1.0, edit=edit, fake_bus=fake_bus)
    rej = c.rejected_frames
    assert rej.get("unknown_id") == 1 and rej.get("bad_dlc") == 1
    assert rej.get("wrong_sample", 0) + rej.get("stale", 0) >= 1
    assert c.samples_run > 400


@pytest.mark.offline   # lock-step: no node in real time
def test_two_processes_over_udp_multicast_lockstep(params):
    out = loopback(duration_s=2.0, lockstep=True)
    assert out["ok"], out.get("stderr")
    # the controller process ran the law this installation has (the compiled one where
    # pip built it: the process imports the installed package, not a checkout beside it)
    from ddhcd_rt.control import law as law_module

    assert out["law"] == ("compiled" if law_module._LAWCORE is not None else "python")
    assert out["bus"].startswith("udp_multicast:") or out["bus"].startswith("socketcan:")
    assert out["samples"] == 1000 and out["missing_commands"] == 0
    assert out["rejected_frames"] == {"controller": {}, "rig": {}}
    # the HIL result is the offline result, quantised as on the wire: to round-off
    assert out["rms_position_error_m"] == pytest.approx(out["offline_rms_position_error_m"],
                                                        rel=1e-9)


def test_two_processes_real_time(params):
    """Two processes in real time: the loop runs and tracks. How many commands came in
    time is the machine's (a slow day had 406 of 1000): every one that did is timed, and
    every sample is on the rig's books by what it got."""
    out = loopback(duration_s=2.0, lockstep=False, offline=False)
    assert out["worked"], out.get("stderr")  # the targets are the benchmark's (machine's)
    assert out["samples"] == 1000
    a = out["applied"]
    assert 0 < a["fresh"] <= out["command_latency_us"]["n"]
    assert a["fresh"] + a["planned"] + a["idled"] + a["before_a_controller"] == 1000, a
    assert out["rms_position_error_m"] < 0.01


@pytest.mark.offline   # lock-step: no node in real time
@pytest.mark.parametrize("ext", [".asc", ".blf", ".log", ".mf4"])
def test_record_writes_a_python_can_log_of_both_directions(params, gains, tmp_path, ext):
    path = tmp_path / f"run{ext}"
    r, c, _ = run_pair(params, gains, 0.2, record=str(path))
    codec = P.Codec()
    seen = {}
    for m in can.LogReader(str(path)):
        d = codec.decode(m)
        seen[d.name] = seen.get(d.name, 0) + 1
    assert seen["SHAFT"] == seen["PRESSURE"] == seen["POSITION"] == r["samples"] == 100
    assert seen["VALVE_CMD"] >= 99 and seen.get("CTRL_STATUS", 0) >= 1
