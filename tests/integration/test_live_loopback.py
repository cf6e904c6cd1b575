"""``ddhcd live`` against a running loopback, through the Foxglove WebSocket protocol
(subprotocol ``foxglove.sdk.v1``: serverInfo and advertise as JSON, a subscribe, then
binary messages of opcode 1: subscription id u32, log time u64, payload). The values a
subscriber gets equal what the nodes sent, as the DBC decodes the frames heard on the
bus by this test (cantools, not the project's codec)."""

from __future__ import annotations

import json
import random
import socket
import struct
import subprocess
import sys
import threading
import time

import cantools
import pytest

from ddhcd_rt.ops.harness import finish, spawn_ready
from ddhcd_rt.wire.bus import open_bus
from ddhcd_rt.wire.protocol import CTRL_LOG, POSITION, dbc_path

#: lock-step runs: no node in real time (they may run beside another test)
pytestmark = pytest.mark.offline

pytest.importorskip("foxglove")
ws_client = pytest.importorskip("websockets.sync.client")

TOPICS = ("/ddhcd/POSITION", "/ddhcd/CTRL_LOG", "/ddhcd/tracking", "/ddhcd/CTRL_STATUS")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Heard(threading.Thread):
    """Every frame on the bus, as this test hears it, until stopped."""

    def __init__(self, group: str) -> None:
        super().__init__(daemon=True)
        self.bus = open_bus(f"udp_multicast:{group}")  # this group only, every frame
        self.frames: list = []
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            m = self.bus.recv(0.1)
            if m is not None:
                self.frames.append(m)


def test_live_serves_what_the_nodes_sent_and_records_mcap(tmp_path):
    group = f"239.255.{random.randint(0, 255)}.{random.randint(1, 254)}"
    port, mcap = _free_port(), tmp_path / "run.mcap"
    live, ready = spawn_ready([sys.executable, "-m", "ddhcd_rt.cli", "live", "--bus",
                               f"udp_multicast:{group}", "--port", str(port),
                               "--mcap", str(mcap)], timeout_s=60)
    heard = _Heard(group)
    heard.start()
    try:
        assert ready, "ddhcd live did not say READY"
        with ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                               open_timeout=10) as ws:
            info = json.loads(ws.recv(timeout=10))
            assert info["op"] == "serverInfo"
            channels: dict[str, dict] = {}
            while not all(t in channels for t in TOPICS):
                msg = json.loads(ws.recv(timeout=10))
                if msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            for t in TOPICS:  # a JSON schema a Plot panel reads fields from
                assert channels[t]["encoding"] == "json"
                assert "properties" in json.loads(channels[t]["schema"])
            subs = {i: t for i, t in enumerate(TOPICS, start=1)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))
            lb = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "loopback", "--bus",
                                 f"udp_multicast:{group}", "--lockstep", "--duration", "1",
                                 "--json", "--no-offline"], capture_output=True, text=True,
                                timeout=600)
            assert lb.returncode == 0, lb.stderr[-2000:]
            samples = json.loads(lb.stdout)["samples"]
            got: dict[str, list[tuple[int, dict]]] = {t: [] for t in TOPICS}
            t_end = time.monotonic() + 60
            def behind() -> bool:  # frames heard on the bus not served yet
                heard_now = list(heard.frames)
                return any(len(got[f"/ddhcd/{name}"]) < sum(f.arbitration_id == fid
                                                              for f in heard_now)
                           for name, fid in (("POSITION", POSITION), ("CTRL_LOG", CTRL_LOG)))

            while ((len(got["/ddhcd/POSITION"]) < samples or behind())
                   and time.monotonic() < t_end):
                m = ws.recv(timeout=max(0.1, t_end - time.monotonic()))
                if isinstance(m, bytes) and m[0] == 1:
                    sub, t_ns = struct.unpack_from("<IQ", m, 1)
                    got[subs[sub]].append((t_ns, json.loads(m[13:])))
    finally:
        heard.halt.set()
        heard.join(timeout=10)
        heard.bus.shutdown()
        finish(live, 30, terminate=True)
    db = cantools.database.load_file(str(dbc_path()))

    def sent(name: str) -> list[tuple[int, dict]]:
        m = db.get_message_by_name(name)
        return [(int(f.timestamp * 1e9), m.decode(bytes(f.data), decode_choices=False))
                for f in heard.frames if f.arbitration_id == m.frame_id]

    pos, log = sent("POSITION"), sent("CTRL_LOG")
    assert samples == 500 and len(pos) >= samples  # the rig's last report comes after
    assert len(got["/ddhcd/POSITION"]) == len(pos)
    for (t_bus, s), (t_ns, g) in zip(pos, got["/ddhcd/POSITION"], strict=True):
        assert t_ns == pytest.approx(t_bus, abs=1e6)  # the frame's receive time, ns
        for k in ("SampleLow", "Position", "AppliedPiston", "AppliedRod", "AppliedSource"):
            assert g[k] == pytest.approx(s[k], abs=1e-9), (k, g, s)
    served_log = {g["Sample"]: g for _, g in got["/ddhcd/CTRL_LOG"]}
    assert len(log) >= 99 and len(served_log) >= len(log)  # one every 5 samples
    for _, s in log:  # every log frame on the bus was served, with its values
        g = served_log[s["Sample"]]
        for k in ("PositionRef", "VelocityEst", "FractionPiston", "FractionRod"):
            assert g[k] == pytest.approx(s[k], abs=1e-9), (k, g, s)
    # tracking: the position of sample k against the reference logged with k + 1
    by_low = {s["SampleLow"]: s["Position"] for _, s in pos[-200:]}
    tracked = got["/ddhcd/tracking"][-5:]
    assert tracked
    for _, g in tracked:
        assert g["position_mm"] == pytest.approx(by_low[g["sample"] & 0xFF])
        assert g["error_mm"] == pytest.approx(g["position_mm"] - g["reference_mm"])
    states = {g["State_name"] for _, g in got["/ddhcd/CTRL_STATUS"]}
    assert "RUN" in states, states
    data = mcap.read_bytes()
    assert data.startswith(b"\x89MCAP0\r\n") and data.endswith(b"\x89MCAP0\r\n")
    assert b"/ddhcd/POSITION" in data and b"/ddhcd/tracking" in data


def _recorded(path):
    """``ddhcd loopback --lockstep --duration 0.4 --record PATH``: its JSON summary."""
    lb = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "loopback", "--lockstep",
                         "--duration", "0.4", "--record", str(path), "--json",
                         "--no-offline"], capture_output=True, text=True, timeout=600)
    assert lb.returncode == 0, lb.stderr[-2000:]
    return json.loads(lb.stdout)


@pytest.fixture(scope="module")
def log_run(tmp_path_factory):
    """One lock-step loopback recorded to a .log, read by the two tests below (one worker
    runs both: their xdist group)."""
    log = tmp_path_factory.mktemp("log") / "run.log"
    return log, _recorded(log)


@pytest.mark.xdist_group("loopback_log")
def test_a_loopback_recorded_and_plotted(tmp_path, cantools_plot, log_run):
    """``ddhcd loopback --record LOG`` keeps the run's frames (the controller's log of both
    directions), and ``ddhcd plot`` reads every sample of it back."""
    pytest.importorskip("matplotlib")
    from ddhcd_rt.ops.plot import plot_run

    log, out = log_run
    assert out["record"] == str(log)
    counts = plot_run(log, tmp_path / "run.png")
    assert counts["position"] >= out["samples"] == 200
    assert counts["tracking"] >= 39  # CTRL_LOG every 5 samples
    assert (tmp_path / "run.png").stat().st_size > 10_000
    # cantools' own tools read the same log (python-can's .log is candump -L text):
    # `cantools decode` gives the positions ddhcd plot drew, `cantools plot` draws them
    from ddhcd_rt.ops.plot import read_run

    dec = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                          str(dbc_path())], stdin=log.open(), capture_output=True, text=True,
                         timeout=120)
    assert dec.returncode == 0, dec.stderr
    theirs = [float(line.split("Position: ")[1].split(" mm")[0])
              for line in dec.stdout.splitlines() if ":: POSITION(" in line]
    ours = [m["Position"] for _, m in read_run(log)["/ddhcd/POSITION"]]
    assert theirs == pytest.approx(ours) and len(ours) >= 200
    cantools_plot(log, timeout=120)


@pytest.mark.xdist_group("loopback_log")
def test_a_loopback_recorded_to_mf4_or_a_directory_through_the_cli_and_plotted(tmp_path,
                                                                               log_run):
    """``ddhcd run --record FILE.mf4`` (the loopback's controller): ASAM MDF 4 through
    python-can and asammdf, written in batches after the commands; ``--record DIR`` keeps
    the run's log in the directory. The same lock-step run recorded to .log, to .mf4 and
    to a directory reads back the same, sample by sample, and ``ddhcd plot`` in a fresh
    process draws the .mf4."""
    pytest.importorskip("matplotlib")
    from ddhcd_rt.ops.plot import read_run

    runs = {".log": read_run(log_run[0])}
    for suffix in (".mf4", "DIR"):
        log = tmp_path / f"run{suffix}"
        if suffix == "DIR":       # --record DIR: the run's log kept in it, as .blf
            log = tmp_path / "runs"
            log.mkdir()
        out = _recorded(log)
        if suffix == "DIR":
            (kept,) = log.iterdir()
            assert kept.suffix == ".blf" and out["record"] == str(kept)
            log = kept
        runs[suffix] = read_run(log)
    assert (tmp_path / "run.mf4").read_bytes()[:3] == b"MDF"
    pos = {s: [m["Position"] for _, m in r["/ddhcd/POSITION"]] for s, r in runs.items()}
    assert len(pos[".mf4"]) >= 200 and pos[".mf4"] == pytest.approx(pos[".log"])
    assert pos["DIR"] == pytest.approx(pos[".log"])
    cmds = {s: [m["Sample"] for _, m in r["/ddhcd/VALVE_CMD"]] for s, r in runs.items()}
    assert cmds[".mf4"] == cmds[".log"] == cmds["DIR"]
    out = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "plot",
                          str(tmp_path / "run.mf4"), "--out", str(tmp_path / "mf4.png")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "mf4.png").read_bytes()[:4] == b"\x89PNG"
