"""Bad input refused in one line, through the commands and the running nodes: a CSV
reference, a config the wire cannot carry, bad and corrupt gain files, a socketcan bus
on a kernel without CAN, non-finite values in the law, a gain set the loop cannot adopt,
READY on its own descriptor; strict JSON out."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from helpers import CLI, DEFAULT, EMU, GAINS, doc, one_line_error

from ddhcd_rt.config.args import dumps
from ddhcd_rt.config.params import default_params, load_params
from ddhcd_rt.control.gains import gain_set_id, load
from ddhcd_rt.control.law import Controller
from ddhcd_rt.control.references import position_reference
from ddhcd_rt.core.errors import ConfigError, GainError
from ddhcd_rt.runtime.gain_server import make_check
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.bus import open_bus
from plant_emulator.rig import RigNode


# -- bad input that got through or crashed ----------------------------------------------
def test_a_csv_reference_with_a_non_finite_time_is_refused_naming_the_line(params,
                                                                                   tmp_path):
    f = tmp_path / "r.csv"
    f.write_text("t_s,position_m\n0,0.1\nnan,0.12\n2,0.1\n")
    with pytest.raises(ConfigError, match=r"line 3: t_s and position_m must be finite"):
        position_reference(params, str(f))
    f.write_text("t_s,position_m\n0,0.1\n1,inf\n")
    with pytest.raises(ConfigError, match="line 3"):
        position_reference(params, str(f))
    f.write_text("t_s,position_m\n0,0.1\n1,0.1\n1,0.12\n")
    with pytest.raises(ConfigError, match="line 4: t_s 1.0 does not increase"):
        position_reference(params, str(f))
    p = subprocess.run([*CLI, "simulate", "--gains", GAINS, "--reference", str(f),
                        "--duration", "0.5", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "line 4" in one_line_error(p)


def _k_s_as_strings():
    d = json.loads(json.dumps(DEFAULT))
    d["gains"]["K_s"] = [[str(x) for x in row] for row in d["gains"]["K_s"]]
    d["id"] = gain_set_id(d)
    return json.dumps(d)


@pytest.mark.offline   # lock-step: no node in real time
def test_the_law_decides_idle_on_a_non_finite_value_and_the_node_holds(params, gains):
    """Defence in depth: a reference that turns NaN half way (no file reader in the way).
    Every command from then on is idle, the controller holds with the reason, and it never
    motors or pumps on a NaN."""
    def ref(t):
        return 0.1 if t < 0.3 else math.nan

    ch = f"ddhcd-{uuid.uuid4().hex[:8]}-nan"
    rig_bus, ctl_bus = open_bus(f"virtual:{ch}"), open_bus(f"virtual:{ch}")
    watch = open_bus(f"virtual:{ch}")  # all frames (a filter would end recv(timeout=0) early)
    rig = RigNode(params, rig_bus, realtime=False, duration_s=0.6, lockstep_timeout_s=2.0)
    ctl = Controller(gains, params.ddm.chambers_per_bank, ref, 40e5, params.ddm.sample_period_s)
    node = ControllerNode(ctl, ctl_bus, hil=params.hil,
                          sample_period_s=params.ddm.sample_period_s, end_after_silence_s=1.0,
                          timeout_samples=1000, realtime=False)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("c", node.run()))
    t.start()
    rig.run()
    t.join(timeout=30)
    codec = P.Codec()
    modes = {}
    while (m := watch.recv(timeout=0)) is not None:
        if m.arbitration_id == P.VALVE_CMD:
            s = codec.decode(m).signals
            modes[int(s["Sample"])] = (int(s["ModePiston0"]), int(s["ModeRod0"]))
    for b in (rig_bus, ctl_bus, watch):
        b.shutdown()
    c = out["c"]
    assert ("HOLD" in {s for _, s, _ in c.transitions}
            and any(why == "non_finite" for _, _, why in c.transitions))
    nan_from = int(0.3 / params.ddm.sample_period_s) + 1
    late = [v for k, v in modes.items() if k > nan_from + 1]
    assert late and all(v == (0, 0) for v in late)   # idle on the wire, every sample
    assert ctl.faults > 0 and c.samples_run < 300


def test_metrics_and_results_are_strict_json(tmp_path):
    assert dumps({"a": math.nan, "b": [math.inf, 1.0]}) == \
        '{\n  "a": null,\n  "b": [\n    null,\n    1.0\n  ]\n}'
    p = subprocess.run([*CLI, "simulate", "--gains", GAINS, "--duration", "0.3", "--reference",
                        "hold", "--out", str(tmp_path), "--json"], capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr

    def no_constants(name):
        raise AssertionError(f"bare {name} in JSON")

    for text in (p.stdout, (tmp_path / "metrics.json").read_text()):
        json.loads(text, parse_constant=no_constants)


@pytest.mark.parametrize("text, key, words", [
    ("[hil]\nplan_horizon = 9\n", "hil.plan_horizon", "VALVE_CMD carries 8 modes"),
    ("[ddm]\nspeed_rpm = 7000\n", "ddm.speed_rpm", "SHAFT carries up to 6000"),
    ("[relief]\npressure_pa = 700e5\n", "relief.pressure_pa", "transducer range"),
    ("[cylinder]\nstroke_m = 0.32\ndead_volume_rod_m3 = 1e-3\n", "cylinder.stroke_m",
     "POSITION carries"),
    ('[control]\nmodel_accumulators = "no"\n', "control.model_accumulators", "true or false"),
    ("[hil]\nvalve_margin_s = 1.5e-3\n", "hil.valve_margin_s", "half the sample period"),
])
def test_config_refuses_what_the_wire_cannot_carry_and_untyped_booleans(tmp_path, text,
                                                                               key, words):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_params(f)
    assert str(ei.value).startswith(key) and words in str(ei.value)
    p = subprocess.run([*CLI, "config", "--config", str(f)], capture_output=True, text=True)
    assert p.returncode == 2 and key in one_line_error(p)


@pytest.mark.parametrize("active", [
    "[" * 200000,
    json.dumps(doc(model=[])),
    json.dumps(doc(model__timing="sideways")),
    json.dumps(doc(design__Ap=(np.array(DEFAULT["design"]["Ap"]) * 1.001).tolist())),
], ids=["deeply_nested", "model_list", "unknown_timing", "foreign_design_model"])
def test_a_corrupt_active_set_falls_back_to_the_previous_one(params, tmp_path, active,
                                                                   caplog):
    store = GainStore(tmp_path / "state")
    store.commit(DEFAULT, "file")
    store.commit(doc(design_time_s=1.0), "upload")  # previous = DEFAULT
    store.active_path.write_text(active)
    caplog.set_level("WARNING", logger="ddhcd_rt.runtime.gain_store")
    g = store.load_active(make_check(params))
    said = [r.getMessage() for r in caplog.records if r.name == "ddhcd_rt.runtime.gain_store"]
    assert g is not None and g.id == DEFAULT["id"]
    assert len(said) == 1 and "active.json unusable" in said[0] and "previous" in said[0]
    # the controller starts with it, says why, and runs
    p = subprocess.run([*CLI, "run", "--bus", f"virtual:{uuid.uuid4().hex[:6]}", "--state-dir",
                        str(store.dir), "--gains", GAINS, "--duration", "0.2", "--summary",
                        str(tmp_path / "s.json")], capture_output=True, text=True)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "active.json unusable" in p.stderr
    assert json.loads((tmp_path / "s.json").read_text())["gains_id"] == DEFAULT["id"]


@pytest.mark.parametrize("content, words", [
    ("[" * 200000, "nested too deeply"),
    (b"\x89PNG\r\n\x1a\n\x00\xff\xfe binary", "not a text file"),
    (_k_s_as_strings(), "gains.K_s: expected numbers, found str"),
    (json.dumps(doc(extra=1)), "extra: unknown key"),
    (json.dumps(doc(model=[])), "model: expected a JSON object"),
    (json.dumps(doc(gains__L="[[1]]")), "gains.L: expected an array"),
], ids=["nested", "binary", "strings", "unknown_key", "model_list", "L_string"])
def test_bad_gain_files_are_refused_in_one_line_exit_3(params, tmp_path, content, words):
    f = tmp_path / "g.json"
    (f.write_bytes if isinstance(content, bytes) else f.write_text)(content)
    with pytest.raises(GainError, match=words):
        load(f, params.fingerprint(), params.ddm.sample_period_s)
    p = subprocess.run([*CLI, "simulate", "--gains", str(f), "--duration", "0.1", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    line = one_line_error(p)
    assert p.returncode == 3 and line.startswith("ddhcd simulate: gain set refused:") and \
        words in line


@pytest.mark.skipif(Path("/proc/net/can").exists(), reason="this kernel has CAN")
def test_socketcan_without_kernel_can_is_one_line():
    for argv in ([*CLI, "run", "--bus", "socketcan:can0", "--gains", GAINS],
                 [*EMU, "run", "--bus", "socketcan:can0"],
                 [*CLI, "gains", "show", "--bus", "socketcan:can0"]):
        p = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "this kernel has no SocketCAN" in one_line_error(p)


def test_a_set_the_loop_cannot_adopt_is_refused_and_the_loop_goes_on(params, gains):
    from ddhcd_rt.control.gains import validate
    from ddhcd_rt.design.lqr import design

    reduced = validate(design(params, "reduced"), params.fingerprint(), 0.002)
    ch = uuid.uuid4().hex
    with can.Bus(interface="virtual", channel=ch) as bus:
        node = ControllerNode(Controller(gains, 20, lambda t: 0.1, 40e5, 0.002), bus,
                              hil=default_params().hil, sample_period_s=0.002,
                              duration_s=3.0)
        t = threading.Thread(target=node.run)
        t.start()
        with pytest.raises(GainError, match="could not adopt.*another state layout"):
            node.swaps.request(reduced, "upload", timeout_s=2.0)
        assert t.is_alive() and node.ctl.g.id == gains.id
        node.stop()
        t.join(timeout=10)


def test_ready_comes_on_its_own_descriptor_not_on_stdout(tmp_path):
    from ddhcd_rt.ops.harness import spawn_ready

    proc, ok = spawn_ready([*CLI, "run", "--bus", f"virtual:{uuid.uuid4().hex[:6]}",
                            "--gains", GAINS, "--duration", "0.3"], timeout_s=120,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    out, _ = proc.communicate(timeout=60)
    assert ok and proc.returncode == 0
    assert json.loads(out)["node"] == "controller"  # stdout is the summary, and only it
    # a process that never says READY is given up on at the timeout, not waited for
    t0 = time.monotonic()
    proc, ok = spawn_ready([sys.executable, "-c", "import time; time.sleep(30)"],
                           timeout_s=0.5)
    proc.kill()
    proc.wait()
    assert not ok and time.monotonic() - t0 < 5
