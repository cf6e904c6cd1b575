"""The controller and the plant emulator on a real SocketCAN bus (vcan0)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import can
import pytest

from ddhcd_rt.ops.harness import spawn_ready
from ddhcd_rt.ops.loopback import loopback
from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.bus import open_bus

BUS = "socketcan:vcan0"
# a controller fed frames by hand, in a guest about 14 times slower than real time: frames
# sent by hand have no deadlines, and the guest wakes a process later than a sample period
# (a sample read that late is, in real time, caught up on without a command: a CI run
# failed on it). So the controller runs as against a lock-step rig: no sample is too old
# to answer, and a 2 s sample timeout.
BY_HAND = ("--lockstep",)


def test_socketcan_round_trip_through_the_codec():
    codec = P.Codec()
    a = open_bus(BUS)
    b = open_bus(BUS, receive_ids=(P.PRESSURE,))
    try:
        a.send(can.Message(arbitration_id=0x333, data=b"\x01" * 8, is_extended_id=False))
        a.send(codec.pressure(7, 47e5, 40e5, 3))
        m = b.recv(timeout=2.0)
        # the kernel filter let only the id b asked for through
        assert m is not None and m.arbitration_id == P.PRESSURE
        d = codec.decode(m)
        assert d.signals["PressurePiston"] == pytest.approx(47.0)
        assert b.recv(timeout=0.2) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_a_filtered_bus_never_hands_out_a_frame_from_before_its_filter():
    """python-can binds before it filters: frames from that instant must not leak out of
    open_bus (a heartbeat read as a valve command failed a CI run). A peer babbles at full
    speed while a filtered socket is opened 300 times."""
    import threading

    stop = threading.Event()
    sent = [0]

    def babble():
        with open_bus(BUS) as tx:
            m = can.Message(arbitration_id=0x201, data=b"\x00" * 8, is_extended_id=False)
            while not stop.is_set():
                try:
                    tx.send(m)
                    sent[0] += 1
                except can.CanOperationError:
                    time.sleep(0)

    t = threading.Thread(target=babble)
    t.start()
    leaked = []
    try:
        while sent[0] == 0:
            time.sleep(0.001)
        for _ in range(300):
            with open_bus(BUS, receive_ids=(P.VALVE_CMD,)) as rx:
                m = rx.recv(timeout=0)
                if m is not None:
                    leaked.append(hex(m.arbitration_id))
    finally:
        stop.set()
        t.join()
    assert sent[0] > 1000
    assert leaked == []


def _wait_in_file(path, needle, proc, timeout=60.0):
    """Wait until ``needle`` shows up in the file a tool writes (its own word that it is
    recording), re-sending the probe that should produce it."""
    t_end = time.monotonic() + timeout
    with open_bus(BUS) as probe:
        while time.monotonic() < t_end:
            probe.send(can.Message(arbitration_id=0x7FF, data=b"\xaa", is_extended_id=False))
            if path.exists() and needle in path.read_text():
                return
            assert proc.poll() is None, "the tool died"
            time.sleep(0.05)
    raise AssertionError(f"{needle!r} never appeared in {path}")


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    """One lock-step loopback of 1 s on vcan0 with candump recording the bus beside it:
    the two tests below read the same run (two runs cost the guest 100 s each)."""
    log = tmp_path_factory.mktemp("candump") / "run.log"
    with open(log, "w") as fh:
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=fh)
    try:
        _wait_in_file(log, "7FF#AA", dump)
        out = loopback(bus=BUS, duration_s=1.0, lockstep=True)
    finally:
        dump.terminate()
        dump.wait(timeout=10)
    return out, log


def test_controller_and_plant_over_vcan_lockstep(lockstep_run):
    out, _ = lockstep_run
    assert out["ok"], out.get("stderr")
    assert out["samples"] == 500 and out["missing_commands"] == 0
    assert out["rejected_frames"] == {"controller": {}, "rig": {}}
    assert out["rms_position_error_m"] == pytest.approx(out["offline_rms_position_error_m"],
                                                        rel=1e-9)


def test_a_loop_over_socketcan_falls_back_to_the_plans(params, gains, fake_bus):
    """Both nodes on vcan0, the rig in lock-step with a short wait: every 10th valve
    command is kept from the bus, and the rig, whose wait for it runs out, latches that
    sample from the plan the command before carried, over real SocketCAN frames; the
    controller reads the reports and never idles or holds for it."""
    import threading

    from ddhcd_rt.runtime.node import ControllerNode
    from ddhcd_rt.runtime.service import make_controller
    from plant_emulator.rig import RigNode

    kept = {"commands": 0, "dropped": []}

    def every_tenth_command_lost(m, _n):
        if m.arbitration_id != P.VALVE_CMD:
            return [m]
        kept["commands"] += 1
        if kept["commands"] > 20 and kept["commands"] % 10 == 0:
            kept["dropped"].append(int(P.Codec().decode(m).signals["Sample"]))
            return []
        return [m]

    rig_bus = open_bus(BUS, receive_ids=P.CTRL_TO_RIG)
    ctl_bus = fake_bus(inner=open_bus(BUS, receive_ids=P.CTRL_RECEIVES),
                       edit=every_tenth_command_lost)
    rig = RigNode(params, rig_bus, realtime=False, duration_s=0.6, lockstep_timeout_s=0.1)
    node = ControllerNode(make_controller(params, gains, None), ctl_bus,
                          hil=params.hil, sample_period_s=params.ddm.sample_period_s,
                          end_after_silence_s=3.0,
                          timeout_samples=1000, realtime=False)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("ctl", node.run()))
    t.start()
    try:
        rs = rig.run()
    finally:
        t.join(timeout=60)
        rig_bus.shutdown()
        ctl_bus.shutdown()
    cs = out["ctl"]
    dropped = [k for k in kept["dropped"] if k < rs["samples"] - 1]  # latched by the end
    lost = len(dropped)
    assert lost >= 20
    # the command after a lost one fails its E2E counter (a skip) and is not used either:
    # the plan of the one before covers both samples, at ages 1 and 2. Any other sample
    # on a plan is one whose own command came after the rig's wait ran out (the guest is
    # ~14 times slower than real time and stalls now and then): the record says which
    events = rs["command_events"]
    planned = sorted(k for k, what, _ in events if what == "planned")
    late = {k for k, what, _ in events if what == "late"}
    bridged = {k for d in dropped for k in (d, d + 1)}
    assert bridged <= set(planned), (sorted(bridged - set(planned)), rs["applied"])
    assert set(planned) - bridged <= late, (sorted(set(planned) - bridged - late), late)
    by_age = rs["applied"]["planned_by_age"]
    assert by_age.get("1", 0) >= lost and by_age.get("2", 0) >= lost, by_age
    rej = dict(rs["rejected_frames"])
    assert rej.pop("counter_skip") == lost and set(rej) <= {"stale"}, rs["rejected_frames"]
    assert rs["applied"]["idled"] == 0 and rs["commands_dropped"] == {}
    assert cs.applied_sources["planned"] == rs["applied"]["planned"]
    assert cs.deadline_misses == 0
    holds = [(k, why) for k, st, why in cs.transitions if st == "HOLD"]
    assert all(k == 299 for k, _ in holds), holds   # none but at the stream's end
    assert cs.rms_position_error_m < 0.006


def test_candump_recording_decodes_with_the_dbc(lockstep_run):
    """candump's log of the lock-step run: every frame decodes with the DBC, one
    SHAFT, PRESSURE and POSITION per sample, a command for every sample but the last."""
    out, log = lockstep_run
    assert out["ok"], out.get("stderr")
    codec = P.Codec()
    names = {}
    for m in can.CanutilsLogReader(str(log)):
        if m.arbitration_id == 0x7FF:
            continue
        d = codec.decode(m)  # raises on any frame that does not decode with the DBC
        names[d.name] = names.get(d.name, 0) + 1
    assert names["SHAFT"] == names["PRESSURE"] == names["POSITION"] == out["samples"] == 500
    assert names["VALVE_CMD"] >= 499
    # cantools' own decoder reads candump's log of the run with the project's DBC: every
    # frame but the probe's is a message of it. (cantools' plot of such a log is the host
    # tier's, tests/integration/test_live_loopback.py: matplotlib under TCG took 4 of the
    # guest's minutes)
    from ddhcd_rt.wire.protocol import dbc_path

    with open(log) as fh:
        dec = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(dbc_path())], stdin=fh, capture_output=True, text=True,
                             timeout=600)
    assert dec.returncode == 0, dec.stderr
    lines = [ln for ln in dec.stdout.splitlines() if "7FF#AA" not in ln]
    assert lines and not [ln for ln in lines if "Unknown frame id" in ln]
    assert sum(" :: SHAFT(" in ln for ln in lines) == 500


def _cansend(frame):
    subprocess.run(["cansend", "vcan0", frame], check=True)


def test_cansend_faults_are_rejected_and_counted(tmp_path):
    from ddhcd_rt.control.gains import default_gains_path

    summary = tmp_path / "ctl.json"
    ctl, ready = spawn_ready([sys.executable, "-m", "ddhcd_rt.cli", "run", "--bus", BUS,
                              "--gains", str(default_gains_path()), "--summary", str(summary),
                              "--duration", "600", *BY_HAND], timeout_s=600)
    try:
        assert ready
        codec = P.Codec()
        good = codec.pressure(0, 47e5, 40e5, 5)
        bad_crc = bytes([good.data[0] ^ 0xFF]) + bytes(good.data[1:])
        _cansend(f"101#{bad_crc.hex().upper()}")        # PRESSURE with a wrong CRC
        _cansend("101#0102")                              # PRESSURE with DLC 2
        _cansend("333#1122334455667788")                  # a foreign id: kernel-filtered
        # a valid sample 0; the controller answers with its command for sample 1, so it
        # has read everything sent before (CAN keeps the order)
        with open_bus(BUS, receive_ids=(P.VALVE_CMD,)) as bus:
            for m in (codec.shaft(0, 0.0, 157.0, 0), codec.pressure(0, 47e5, 40e5, 0),
                      codec.position(0, 0.1, 0)):
                bus.send(m)
            reply = bus.recv(timeout=60)
        assert reply is not None and codec.decode(reply).signals["Sample"] == 1
    finally:
        ctl.terminate()
        ctl.wait(timeout=60)
    s = json.loads(summary.read_text())
    # the foreign id never reached the process (kernel filter); the E2E failure made the
    # controller give up the next sample it saw (sample 0: its frames are stale; it may
    # be stopped before it has counted all three), answered with idle for sample 1
    rej = s["rejected_frames"]
    assert rej["bad_crc"] == 1 and rej["bad_dlc"] == 1 and 1 <= rej["stale"] <= 3
    assert set(rej) == {"bad_crc", "bad_dlc", "stale"}


def test_bus_down_and_up_mid_run_holds_and_recovers(wait_for_command):
    import threading

    result = {}
    t = threading.Thread(target=lambda: result.setdefault(
        "out", loopback(bus=BUS, duration_s=3.0, lockstep=True, offline=False)))
    t.start()
    wait_for_command(BUS, 300)  # the loop runs: the command for sample 300 is on the bus
    subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
    time.sleep(0.5)  # the outage itself: half a second without a bus
    subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    t.join(timeout=900)
    out = result["out"]
    states = [(k, s, why) for k, s, why in out["controller"]["transitions"]]
    holds = [x for x in states if x[1] == "HOLD" and x[0] >= 300 and x[2] != "shutdown"]
    assert holds, states
    assert holds[0][2] in ("bus_error", "sample_timeout")
    assert any(s == "RUN" and k > holds[0][0] for k, s, _ in states), states
    assert out["samples"] == 1500
    assert any(k.startswith(("recv_error", "send_error")) for k in out["rig"]["bus_errors"])


def test_error_frames_reach_the_controller_and_are_counted(tmp_path):
    """The controller enables error frames on its socket (CAN_RAW_ERR_FILTER); one on the
    bus is counted, is not a protocol error, and does not stop the loop."""
    from ddhcd_rt.control.gains import default_gains_path

    summary = tmp_path / "ctl.json"
    ctl, ready = spawn_ready([sys.executable, "-m", "ddhcd_rt.cli", "run", "--bus", BUS,
                              "--gains", str(default_gains_path()), "--summary", str(summary),
                              "--duration", "600", *BY_HAND], timeout_s=600)
    codec = P.Codec()
    try:
        assert ready
        with open_bus(BUS, receive_ids=(P.VALVE_CMD,)) as bus:
            # a controller-problem error frame (CAN_ERR_CRTL, 0x004), as a driver reports it
            bus.send(can.Message(arbitration_id=0x004, is_error_frame=True,
                                 data=bytes([0, 0x04, 0, 0, 0, 0, 0, 0]), is_extended_id=False))
            for m in (codec.shaft(0, 0.0, 157.0, 0), codec.pressure(0, 47e5, 40e5, 0),
                      codec.position(0, 0.1, 0)):
                bus.send(m)
            reply = bus.recv(timeout=60)  # read in order: the error frame came first
        assert reply is not None and reply.arbitration_id == P.VALVE_CMD, reply
        assert codec.decode(reply).signals["Sample"] == 1
    finally:
        ctl.terminate()
        ctl.wait(timeout=60)
    s = json.loads(summary.read_text())
    assert s["error_frames"] == 1
    assert s["rejected_frames"] == {}
    assert s["state"] != "FAULT"


def test_full_transmit_queue_is_retried_and_counted(wait_for_command):
    """A token-bucket qdisc on vcan0 (about 780 frames/s, 16 queued) and a babbling third
    node fill the transmit queue for 1.5 s: sends fail with ENOBUFS. Both nodes retry until
    the frame's deadline, count what they gave up (the peer sees the loss as E2E counter
    skips), the controller holds, nobody crashes, and when the babble stops the loop runs
    again to the end."""
    import errno
    import threading

    subprocess.run(["tc", "qdisc", "replace", "dev", "vcan0", "root", "tbf", "rate",
                    "100kbit", "burst", "48", "limit", "16"], check=True)
    flood = {"sent": 0, "enobufs": 0}
    stop = threading.Event()

    def babble(bus):
        m = can.Message(arbitration_id=0x7FE, data=b"\x55" * 8, is_extended_id=False)
        while not stop.is_set():
            try:
                bus.send(m)
                flood["sent"] += 1
            except can.CanOperationError as exc:
                assert exc.error_code == errno.ENOBUFS, exc
                flood["enobufs"] += 1
                time.sleep(0)

    result = {}
    runner = threading.Thread(target=lambda: result.setdefault(
        "out", loopback(bus=BUS, duration_s=1.2, lockstep=True, offline=False)))
    try:
        runner.start()
        wait_for_command(BUS, 100)  # the loop runs
        with open_bus(BUS) as noisy:
            babbler = threading.Thread(target=babble, args=(noisy,))
            babbler.start()
            # the fault lasts 1.5 s of wall time: with the rig's 1 s lock-step timeout the
            # controller then hears nothing for at most 2.5 s, less than the 3 s of silence
            # after which a lock-step loopback controller ends (a 3 s flood could end it)
            stop.wait(1.5)
            stop.set()
            babbler.join()
        # the fault ends with the babble: the shaper goes too (left on, the loop's own
        # frames fill its 780 frames/s now and then, and a frame given up near the end of
        # the run left the controller in HOLD with no sample left to resume on)
        subprocess.run(["tc", "qdisc", "del", "dev", "vcan0", "root"], check=False)
        runner.join(timeout=900)
    finally:
        stop.set()
        subprocess.run(["tc", "qdisc", "del", "dev", "vcan0", "root"], check=False)
    out = result["out"]
    ctl, rig = out["controller"], out["rig"]
    print(json.dumps({"flood": flood, "ctl_retries": ctl["tx_retries"],
                      "ctl_send_errors": ctl["send_errors"], "rig_retries": rig["tx_retries"],
                      "rig_bus_errors": rig["bus_errors"], "transitions": ctl["transitions"],
                      "missing": out["missing_commands"], "rejected": out["rejected_frames"]}))
    assert flood["enobufs"] > 0, flood  # the queue really was full
    # both nodes met ENOBUFS and dealt with it: retried, or gave the frame up and counted it
    assert ctl["tx_retries"] + sum(ctl["send_errors"].values()) > 0, ctl
    assert rig["tx_retries"] + rig["bus_errors"].get("send_error:tx_queue_full", 0) > 0, rig
    assert set(ctl["send_errors"]) <= {"tx_queue_full"}, ctl["send_errors"]
    assert set(rig["bus_errors"]) <= {"send_error:tx_queue_full"}, rig["bus_errors"]
    # a frame given up is a gap in the peer's E2E counters (and the rest of its sample
    # comes too late), nothing else
    for node in ("controller", "rig"):
        assert set(out["rejected_frames"][node]) <= {"counter_skip", "wrong_sample", "stale"}
    assert out["samples"] == 600  # the rig's shaft kept turning to the end
    # the controller held during the fault, and ran again after it (to the last sample; then
    # the rig stops and the controller times out, as at the end of every run)
    states = [t for t in ctl["transitions"] if t[2] != "shutdown" and t[0] < 599]
    assert any(s == "HOLD" for _, s, _ in states), states
    assert states[-1][1] == "RUN", states
    assert ctl["samples_run"] > 300


def test_gain_upload_over_socketcan(tmp_path):
    """The gain transfer over real SocketCAN: the controller's kernel filter lets GAIN_REQ
    in, the CLI's lets GAIN_RESP in; a good upload is active, a wrong key is refused."""
    from ddhcd_rt.control.gains import default_gains_path
    from ddhcd_rt.wire import gain_transfer as gp

    key, other = tmp_path / "key", tmp_path / "other"
    gp.write_key(key)
    gp.write_key(other)
    doc = json.loads(default_gains_path().read_text())
    ctl, ready = spawn_ready([sys.executable, "-m", "ddhcd_rt.cli", "run", "--bus", BUS,
                              "--gains", str(default_gains_path()), "--state-dir",
                             str(tmp_path / "state"), "--key", str(key), "--duration", "600"],
                             timeout_s=600)
    cli = [sys.executable, "-m", "ddhcd_rt.cli", "gains"]
    try:
        assert ready
        (tmp_path / "g.json").write_text(json.dumps(doc))
        bad = subprocess.run([*cli, "upload", str(tmp_path / "g.json"), "--bus", BUS, "--key",
                              str(other), "--timeout", "120"], capture_output=True, text=True)
        assert bad.returncode == 3 and "does not match this key" in bad.stderr, bad.stderr
        good = subprocess.run([*cli, "upload", str(tmp_path / "g.json"), "--bus", BUS,
                               "--key", str(key), "--json", "--timeout", "120"],
                              capture_output=True, text=True)
        assert good.returncode == 0, good.stderr
        assert json.loads(good.stdout)["uploaded"] == doc["id"]
        show = subprocess.run([*cli, "show", "--bus", BUS, "--json", "--timeout", "120"],
                              capture_output=True, text=True)
        info = json.loads(show.stdout)
        assert info["source"] == "upload" and info["active_id"] == doc["id"]
    finally:
        ctl.terminate()
        ctl.wait(timeout=60)


def test_commission_listens_and_measures_the_sensors_over_socketcan(tmp_path):
    """``ddhcd commission`` (listen, sensors) against the emulator on vcan0, both on a
    config with a twentieth of the shaft speed and a ten times coarser kernel step (40 ms
    samples of 200 steps, a tenth of the default's work a second: the guest is some 14
    times slower than real time, and these steps run in real time; a slower shaft alone
    kept the work a second, and the guest's rig took 53 ms a sample). At 20 ms samples
    the plans' 120 ms did not bridge the guest's stalls on a slow day of the host (the
    rig idled, the controller held on rig_idled in all three attempts); 40 ms give 240."""
    cfg = tmp_path / "slow.toml"
    cfg.write_text("[ddm]\nspeed_rpm = 75\n\n[simulation]\nstep_s = 2.0e-4\n")
    rig, ready = spawn_ready([sys.executable, "-m", "plant_emulator.cli", "run", "--bus", BUS,
                              "--config", str(cfg), "--duration", "600"], timeout_s=900)
    try:
        assert ready
        p = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "commission", "--bus", BUS,
                            "--config", str(cfg), "--out", str(tmp_path / "c"),
                            "--steps", "listen,sensors", "--step-seconds", "6", "--json"],
                           capture_output=True, text=True, timeout=900)
    finally:
        rig.terminate()
        rig.wait(timeout=60)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads(p.stdout)
    lis, sen = rep["steps"]["listen"], rep["steps"]["sensors"]
    assert lis["ok"] and lis["shaft_rpm"] == pytest.approx(75, rel=0.02)
    assert lis["sample_period_ms"] == pytest.approx(40.0, rel=0.1)
    assert sen["samples"] >= 100 and sen["trip"] is None
    for bank in ("piston", "rod"):   # the default sensors' 0.2 bar
        assert 0.1 < sen["pressure_noise_bar"][bank] < 0.3
    assert (tmp_path / "c" / "sensors.blf").stat().st_size > 0
