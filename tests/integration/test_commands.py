"""Commands run as a user runs them, in a process (or a thread) of their own: the energy
report, the DBC through cantools' own command line, the real-time request held while the
process lives, the vcan tier's result lines as each test ends, a gain swap handed from
the service's thread to the loop's."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import cantools
import pytest

from ddhcd_rt.core import rt
from ddhcd_rt.core.errors import GainError
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.protocol import Codec

pytestmark = pytest.mark.offline  # runs no node in real time

ROOT = Path(__file__).resolve().parents[2]
CODEC = Codec()
FAST = sorted(CODEC.compiled_ids)
VCAN = Path(__file__).resolve().parents[1] / "vcan"



def test_plant_bench_gives_the_median_of_its_runs_and_the_reference_beside():
    """``plant-emulator bench --repeats 3 --json``: three fresh plants' rates and their
    median, the stiff reference's run of the same decisions with its figures, and the
    fixed-step stroke volumes within 5e-3 of the reference's."""
    import statistics

    r = subprocess.run([sys.executable, "-m", "plant_emulator.cli", "bench", "--seconds",
                        "0.5", "--reference-seconds", "0.04", "--repeats", "3", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    b = json.loads(r.stdout)
    assert len(b["realtime_factors"]) == 3 and min(b["realtime_factors"]) > 0
    assert b["realtime_factor"] == statistics.median(b["realtime_factors"])
    assert b["reference_segments"] > 0 and b["strokes"] > 100
    # the reference is the slow one, by orders of magnitude, in the same run
    assert b["speedup_vs_reference"] > 10
    assert b["reference_realtime_factor"] < b["fixed_step_realtime_factor_same_run"]
    assert 0 < b["stroke_volume_error"] < 5e-3


def test_ddhcd_energy_cli_writes_the_report(tmp_path):
    """``ddhcd energy --json --out DIR`` in a fresh process: the table, the files."""
    out = tmp_path / "energy"
    r = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "energy", "--duration", "1",
                        "--loads", "heavy", "--kp", "10", "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    (point,) = res["points"]
    assert point["name"] == "heavy" and point["load_force_n"] == 10e3
    assert set(point["drives"]) == {"ddhcd", "valve_load_sensing", "valve_constant_pressure"}
    for f in ("energy.json", "summary.md", "energy_losses.png", "energy_pressures.png"):
        assert (out / f).stat().st_size > 0, f
    assert json.loads((out / "energy.json").read_text())["points"][0]["name"] == "heavy"
    assert "Saving of the D-DHCD" in (out / "summary.md").read_text()
    # from the grid: the D-DHCD's shaft in and back make its net shaft work, and a drive
    # that cannot regenerate draws at least as much as one that can
    dd = point["drives"]["ddhcd"]
    el = dd["electric_j"]
    assert el["shaft_in_j"] - el["shaft_back_j"] == pytest.approx(dd["shaft_j"], rel=1e-6,
                                                                  abs=1e-6)
    assert el["not_regenerating"] >= el["regenerating"]
    assert set(point["electric_saving_vs_load_sensing"]) == {"regenerating",
                                                             "not_regenerating"}
    assert "From the grid" in (out / "summary.md").read_text()


def test_dbc_loads_in_cantools_and_dumps_cleanly():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(ROOT / "dbc/ddhcd.dbc")],
                         capture_output=True, text=True, check=True)
    assert "VALVE_CMD" in out.stdout and "Cycle time:     2 ms" in out.stdout
    db = cantools.database.load_file(str(ROOT / "dbc/ddhcd.dbc"), strict=True)
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {"VALVE_CMD": P.VALVE_CMD, "SHAFT": P.SHAFT, "PRESSURE": P.PRESSURE,
                   "POSITION": P.POSITION, "ACCUMULATOR": P.ACCUMULATOR,
                   "CTRL_STATUS": P.CTRL_STATUS, "RIG_STATUS": P.RIG_STATUS,
                   "GAIN_REQ": P.GAIN_REQ, "GAIN_RESP": P.GAIN_RESP,
                   "CTRL_INFO": P.CTRL_INFO, "RIG_INFO": P.RIG_INFO,
                   "CTRL_LOG": P.CTRL_LOG}
    # every frame a decision depends on is E2E protected
    for fid in (P.VALVE_CMD, P.SHAFT, P.PRESSURE, P.POSITION):
        assert fid in CODEC.e2e_ids


@pytest.mark.skipif(not os.access(rt.CPU_LATENCY_DEV, os.R_OK | os.W_OK),
                    reason="needs /dev/cpu_dma_latency (root)")
def test_the_kernel_takes_the_request_while_the_process_lives():
    """The kernel's aggregate (reading the device) is 0 while a process holds 0, and back
    to what it was when the process is gone (in a child: this one keeps its CPUs)."""
    def current() -> int:
        with open(rt.CPU_LATENCY_DEV, "rb") as fh:
            return struct.unpack("i", fh.read(4))[0]

    before = current()
    code = ("import struct, sys; from ddhcd_rt.core import rt\n"
            "print(rt.hold_cpu_latency(0))\n"
            f"print(struct.unpack('i', open({rt.CPU_LATENCY_DEV!r}, 'rb').read(4))[0])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[0] == "CPU wake-up latency <= 0 us" and int(out[1]) == 0
    assert current() == before


def test_each_result_is_written_as_the_test_ends(tmp_path):
    shutil.copy(VCAN / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_some.py").write_text(
        "import pytest\n"
        "@pytest.fixture\n"
        "def broken():\n    raise RuntimeError('setup went wrong')\n"
        "def test_good():\n    assert True\n"
        "def test_bad():\n    assert 1 + 1 == 3, 'arithmetic'\n"
        "def test_setup(broken):\n    pass\n"
        "@pytest.mark.skip(reason='not here')\n"
        "def test_skipped():\n    pass\n")
    results = tmp_path / "results"
    env = dict(os.environ, DDHCD_VCAN_RESULTS=str(results))
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        str(tmp_path)], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    assert p.returncode == 1, p.stdout + p.stderr
    text = results.read_text()
    heads = [ln.split(" (")[0] for ln in text.splitlines() if ln.startswith("vcan-test:")]
    assert heads == ["vcan-test: PASSED test_some.py::test_good",
                     "vcan-test: FAILED test_some.py::test_bad",
                     "vcan-test: ERROR test_some.py::test_setup",
                     "vcan-test: SKIPPED test_some.py::test_skipped"], text
    assert "arithmetic" in text and "setup went wrong" in text   # the failures' text


def test_a_swap_is_answered_with_its_first_sample_or_its_error():
    swaps, got = GainSwaps(), {}

    def service(gid):
        try:
            got[gid] = swaps.request(SimpleNamespace(id=gid), "upload", timeout_s=30)
        except GainError as exc:
            got[gid] = str(exc)

    t = threading.Thread(target=service, args=("a1",))
    t.start()
    while not swaps.pending:   # the service thread has asked (its own event, no sleep)
        t.join(0.001)
    req = swaps.take()
    assert not swaps.pending and req.gains.id == "a1" and req.source == "upload"
    swaps.adopted(req, 120, previous="00", bump=0.01)
    t.join()
    assert got["a1"] == 120
    assert swaps.switches == [{"sample": 120, "id": "a1", "previous": "00",
                               "source": "upload", "bump": 0.01}]
    t = threading.Thread(target=service, args=("b2",))
    t.start()
    while not swaps.pending:
        t.join(0.001)
    swaps.failed(swaps.take(), "ValueError: wrong size")
    t.join()
    assert "could not adopt set b2: ValueError: wrong size" in got["b2"]
    assert len(swaps.switches) == 1


def test_a_reader_that_went_away_ends_the_command_quietly():
    """``ddhcd protocol --bus-load | head -0``: stdout a pipe whose reader is gone before
    the first line; the command ends with 141 (as SIGPIPE would) and writes nothing on
    stderr (it once ended in a BrokenPipeError traceback)."""
    r, w = os.pipe()
    os.close(r)                       # the reader is gone before the command writes
    try:
        p = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "protocol", "--bus-load"],
                           stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)
    assert p.returncode == 141 and p.stderr == "", p.stderr


def test_reproduce_prints_its_summary_as_json(tmp_path):
    """``ddhcd reproduce --json``: the summary the markdown is made from, on stdout; the
    files are written as without it."""
    p = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "reproduce", "--duration",
                        "0.3", "--out", str(tmp_path), "--json"], capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(p.stdout)
    assert set(s) >= {"agreement_rad_s", "without_ddm", "with_ddm", "servo"}
    assert s == json.loads((tmp_path / "summary.json").read_text())
    assert (tmp_path / "summary.md").read_text().startswith("# Reproduction")


def test_an_operating_point_reports_each_of_its_runs():
    """``ddhcd energy``'s bar counts runs, not loads (a tick per load in 142 s): one
    operating point makes ``runs_per_point`` closed-loop runs and says each."""
    from ddhcd_rt.ops.energy import LOADS, operating_point, runs_per_point

    said: list[str] = []
    kps = (10.0, 40.0)
    p = operating_point(None, "nominal", LOADS["nominal"], "sine", 0.4, kps, tick=said.append)
    assert len(said) == runs_per_point(kps) == 5
    assert said[0] == "D-DHCD" and said[1:] == [
        "load_sensing kp 10", "load_sensing kp 40",
        "constant_pressure kp 10", "constant_pressure kp 40"]
    assert set(p["drives"]) == {"ddhcd", "valve_load_sensing", "valve_constant_pressure"}
