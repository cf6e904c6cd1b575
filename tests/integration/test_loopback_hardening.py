"""Bad input and odd drives with the nodes running (threads, processes, a udp bus): a
malformed datagram in a running loop, a fault run whose rig does not start, a loopback at
1200 rpm, a 40-chamber drive, a loopback on a 500 kbit/s wire. The same kinds of checks
without running nodes are in tests/unit/test_hardening.py."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import can
import pytest

from ddhcd_rt.config.params import default_params, load_params
from ddhcd_rt.control.law import Controller
from ddhcd_rt.ops.loopback import MISSED_TARGET_EXIT, TIMING_TARGETS
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.bus import open_bus


def test_a_malformed_datagram_is_one_rejected_frame_not_a_bus_outage(params, gains):
    """On udp_multicast, datagrams that are not packed frames: each is one rejected frame
    (``malformed``), the loop does not hold for a bus error nor sleep."""
    import random

    group = f"239.255.{random.randint(0, 255)}.{random.randint(1, 254)}"
    bus = open_bus(f"udp_multicast:{group}", receive_ids=P.CTRL_RECEIVES)
    node = ControllerNode(Controller(gains, 20, lambda t: 0.1, 40e5, 0.002), bus,
                          hil=default_params().hil, sample_period_s=0.002, duration_s=1.5)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("c", node.run()))
    t.start()
    port = bus._multicast.port  # python-can's default udp_multicast port
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    time.sleep(0.3)  # the loop runs by itself; the datagrams may come at any time
    for _ in range(5000):
        tx.sendto(b"\xc1 not msgpack", (group, port))
    tx.close()
    t.join(timeout=30)
    bus.shutdown()
    c = out["c"]
    assert c.rejected_frames.get("malformed", 0) >= 4000
    assert not [tr for tr in c.transitions if tr[2] == "bus_error"]

def test_a_fault_run_whose_rig_does_not_start_leaves_nothing_running(monkeypatch):
    """The rig's process ends without READY (its command fails) while the controller,
    started with it, comes up: the run says which did not start, and the controller is
    not left running."""
    from ddhcd_rt.ops import faults, harness

    started = []
    real_spawn, real_init = harness.spawn, harness.Nodes.__init__

    def spawn(cmd, **kw):
        p, r = real_spawn(cmd, **kw)
        started.append(p)
        return p, r

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        self.rig_cmd = [sys.executable, "-c", "raise SystemExit('no rig (on purpose)')"]

    monkeypatch.setattr(harness, "spawn", spawn)
    monkeypatch.setattr(harness.Nodes, "__init__", init)
    with pytest.raises(RuntimeError, match=r"rig did not start: .*on purpose"):
        faults.run_fault(faults.Fault("drop"), duration_s=1.0)
    assert len(started) == 2 and all(p.poll() is not None for p in started)


def test_a_rig_without_its_go_ends_without_a_sample(tmp_path):
    """``plant-emulator run --start-fd N``: READY, then the loop waits for the go; the
    supervisor gone without one (the descriptor closed empty), the rig ends at once,
    cleanly, having sent no sample."""
    import os

    from ddhcd_rt.ops import harness

    go_r, go_w = os.pipe()
    summary = tmp_path / "rig.json"
    proc, r = harness.spawn([sys.executable, "-m", "plant_emulator.cli", "run", "--bus",
                             "udp_multicast:239.74.3.77", "--duration", "60", "--summary",
                             str(summary), "--start-fd", str(go_r)], pass_fds=(go_r,))
    os.close(go_r)
    assert harness.read_ready(r, 300)
    os.close(go_w)
    assert proc.wait(timeout=60) == 0
    assert json.loads(summary.read_text())["samples"] == 0


@pytest.mark.offline   # lock-step: no node in real time
def test_a_loopback_at_1200_rpm_keeps_the_dbc_cycles(tmp_path):
    """Speed-bound constants are gone: at 1200 rpm (T_s = 2.5 ms) the loop runs, the rig
    sends its status frames every 100 ms (40 samples) and the accumulator every 10 ms."""
    from ddhcd_rt.ops.loopback import loopback

    cfg = tmp_path / "slow.toml"
    # (at 1200 rpm the banks deliver 80 %: the 40 mm sine would ask 1.21 of the piston
    # bank and be refused; 30 mm asks 0.91)
    cfg.write_text("[ddm]\nspeed_rpm = 1200.0\n[reference]\namplitude_m = 0.03\n")
    params = load_params(cfg)
    codec = P.Codec()
    assert codec.every_samples(P.RIG_STATUS, params.ddm.sample_period_s) == 40
    assert codec.every_samples(P.ACCUMULATOR, params.ddm.sample_period_s) == 4
    # what the controller received, from its own recording (a watcher of our own would
    # have to be on the bus before the first frame: on a loaded machine it was not)
    log = tmp_path / "run.log"
    out = loopback(duration_s=1.0, lockstep=True, config=str(cfg),
                   extra_ctl_args=("--record", str(log)))
    got: list[int] = []
    last_k = -1
    for m in can.LogReader(str(log)):
        if m.arbitration_id == P.RIG_STATUS:
            got.append(last_k)
        elif m.arbitration_id == P.SHAFT:
            last_k = int(codec.decode(m).signals["Sample"])
    assert out["ok"], out.get("stderr")
    assert out["samples"] == 400 and out["missing_commands"] == 0
    assert abs(out["rms_position_error_m"] - out["offline_rms_position_error_m"]) < 1e-9
    assert len(got) >= 5 and all(b - a == 40 for a, b in zip(got, got[1:], strict=False))


def test_a_loopback_on_the_wire_time_of_a_500k_bus():
    """``--wire-time 500000``: the emulator serialises every frame for its worst-case bit
    time (270 us), each node's in order, arbitration by id: POSITION is off the wire two
    frames after SHAFT, the command waits at most for the frame on the wire; the loop
    still runs, the late commands bridged by their plans. (The share of samples the rig
    had a command or plan for depends on the machine's stalls: a bound loose enough for a
    loaded CI machine; the benchmark figures are in docs/protocol.md.)"""
    out = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "loopback", "--duration",
                          "3", "--wire-time", "500000", "--json", "--no-offline"],
                         capture_output=True, text=True, timeout=900)
    # it worked; whether this machine met the tracking targets is its own (the exit code
    # says which: 0 met, MISSED_TARGET_EXIT missed, and the JSON names them; the
    # absolute timing targets are said, not judged)
    assert out.returncode in (0, MISSED_TARGET_EXIT), out.stderr[-3000:]
    r = json.loads(out.stdout)
    tracking = [n for n in r["targets_missed"] if n not in TIMING_TARGETS]
    assert (out.returncode == 0) == (not tracking), r["targets"]
    w = r["wire"]
    assert w["bitrate"] == 500000 and r["worked"]
    d = w["queue_delay_us"]
    # SHAFT, the first of its sample, waits only for what the controller had on the wire
    # or queued before it (0x080 wins the arbitration): nothing on a machine that keeps
    # time; a controller late on a slow machine sends its command about the sample
    # instant: at most its command and one more
    assert d["0x100"]["p50"] <= 2 * 270 + 20
    # POSITION waits for SHAFT and PRESSURE of its own sample on the wire (2 x 270 us)
    # less the time the rig took to queue it after SHAFT, which is inside its publish (a
    # slow day's rig took 45 us more to get there), and at most one command of the
    # controller's that was queued meanwhile; the arbitration itself is
    # tests/unit/test_wiretime.py's
    publish = r["rig"]["publish_us"]["p50"]
    behind = d["0x102"]["p50"] - d["0x100"]["p50"]
    assert 2 * 270 - publish <= behind <= 3 * 270 + 20, d
    assert d["0x080"]["p50"] <= 270                   # at most the frame on the wire
    # the DBC's cyclic frames at 500 kbit/s, worst-case stuffing: ~0.57
    assert 0.45 <= w["load"] <= 0.70, w
    a = r["applied"]
    covered = a["fresh"] + a["planned"] + a["idled_while_the_rig_was_late"]
    assert covered >= 0.8 * r["samples"], a


@pytest.mark.offline   # lock-step: no node in real time
def test_a_40_chamber_drive_runs_now_that_commands_carry_modes(tmp_path):
    """A drive with `chambers_per_bank = 40` (its chamber numbers do not fit a VALVE_CMD
    field, which once killed the controller on its first encode): the commands carry
    modes (the chamber follows from the sample), so such a drive is
    carried: designed for, run in lock-step over a bus, equal to its offline run."""
    cfg = tmp_path / "c40.toml"
    # (four frames in every 1 ms sample: 572 kbit/s, which a 500 kbit/s bus cannot take)
    cfg.write_text("[ddm]\nchambers_per_bank = 40\n[hil]\nbus_bitrate_bit_s = 1000000.0\n")
    out = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "loopback", "--config",
                          str(cfg), "--lockstep", "--duration", "0.5", "--json"],
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    assert r["samples"] == 500  # 1 ms samples: 40 chambers a bank at 1500 rpm
    assert r["controller_state_at_stream_end"] == "RUN"
    assert r["rms_position_error_m"] == pytest.approx(r["offline_rms_position_error_m"],
                                                      rel=1e-9)


def test_bench_loop_runs_the_law_and_the_floor_and_says_their_ratios(tmp_path):
    """``ddhcd bench --loop --pairs 1``: one real-time run of the law and one of the floor
    (no law: nothing tracked), each with its figures; the ratios are the law's figures
    over the floor's, the steal is said, and the exit code is the verdict's."""
    out = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "bench", "--loop",
                          "--pairs", "1", "--duration", "1", "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode in (0, MISSED_TARGET_EXIT), out.stderr[-3000:]
    res = json.loads(out.stdout)
    (pair,) = res["pairs"]
    law, floor = pair["law"], pair["floor"]
    assert pair["order"] == ["law", "floor"] and res["worked"]
    assert floor["timing_floor"] and not law["timing_floor"]
    assert law["rms_position_error_m"] is not None and floor["rms_position_error_m"] is None
    for run in (law, floor):
        assert run["samples"] >= 400 and run["controller_compute_us"]["p99"] > 0
        assert "steal_share" in run
    want = law["controller_compute_us"]["p99"] / floor["controller_compute_us"]["p99"]
    assert pair["ratios"]["controller_time_ratio_p99"] == pytest.approx(want)
    assert res["ratios"] == pair["ratios"]    # the median of one pair is that pair
    assert res["verdict"].startswith("OK" if out.returncode == 0 else "MISSED")
