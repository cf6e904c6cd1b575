"""Issue 11, "Hardening": bad input, a hostile bus and smaller defects found by trying the
product as a new user and an attacker would. Each test names the item of the issue it
covers; each failed on main before the fix (6f3e72e)."""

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

from ddhcd_rt.config.args import dumps
from ddhcd_rt.config.params import default_params, load_params
from ddhcd_rt.control.gains import default_gains_path, gain_set_id, load
from ddhcd_rt.control.law import Controller
from ddhcd_rt.control.references import position_reference
from ddhcd_rt.core.errors import ConfigError, GainError
from ddhcd_rt.runtime.gain_server import make_check
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.bus import open_bus
from plant_emulator.rig import RigNode

CLI = [sys.executable, "-m", "ddhcd_rt.cli"]
EMU = [sys.executable, "-m", "plant_emulator.cli"]
GAINS = str(default_gains_path())
DEFAULT = json.loads(default_gains_path().read_text())


def _doc(**edits):
    d = json.loads(json.dumps(DEFAULT))
    for path, value in edits.items():
        cur = d
        *head, last = path.split("__")
        for k in head:
            cur = cur[k]
        cur[last] = value
    d["id"] = gain_set_id(d)
    return d


def _one_line_error(p: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert lines, p
    return lines[-1]


# -- item 2: bad input that got through or crashed ----------------------------------------------
def test_item2_a_csv_reference_with_a_non_finite_time_is_refused_naming_the_line(params,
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
    assert p.returncode == 2 and "line 4" in _one_line_error(p)


def test_item2_the_law_decides_idle_on_a_non_finite_value_and_the_node_holds(params, gains):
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


def test_item2_metrics_and_results_are_strict_json(tmp_path):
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
def test_item2_config_refuses_what_the_wire_cannot_carry_and_untyped_booleans(tmp_path, text,
                                                                               key, words):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_params(f)
    assert str(ei.value).startswith(key) and words in str(ei.value)
    p = subprocess.run([*CLI, "config", "--config", str(f)], capture_output=True, text=True)
    assert p.returncode == 2 and key in _one_line_error(p)


@pytest.mark.parametrize("active", [
    "[" * 200000,
    json.dumps(_doc(model=[])),
    json.dumps(_doc(model__timing="sideways")),
    json.dumps(_doc(design__Ap=(np.array(DEFAULT["design"]["Ap"]) * 1.001).tolist())),
], ids=["deeply_nested", "model_list", "unknown_timing", "foreign_design_model"])
def test_item2_a_corrupt_active_set_falls_back_to_the_previous_one(params, tmp_path, active,
                                                                   caplog):
    store = GainStore(tmp_path / "state")
    store.commit(DEFAULT, "file")
    store.commit(_doc(design_time_s=1.0), "upload")  # previous = DEFAULT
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


def _k_s_as_strings():
    d = json.loads(json.dumps(DEFAULT))
    d["gains"]["K_s"] = [[str(x) for x in row] for row in d["gains"]["K_s"]]
    d["id"] = gain_set_id(d)
    return json.dumps(d)


@pytest.mark.parametrize("content, words", [
    ("[" * 200000, "nested too deeply"),
    (b"\x89PNG\r\n\x1a\n\x00\xff\xfe binary", "not a text file"),
    (_k_s_as_strings(), "gains.K_s: expected numbers, found str"),
    (json.dumps(_doc(extra=1)), "extra: unknown key"),
    (json.dumps(_doc(model=[])), "model: expected a JSON object"),
    (json.dumps(_doc(gains__L="[[1]]")), "gains.L: expected an array"),
], ids=["nested", "binary", "strings", "unknown_key", "model_list", "L_string"])
def test_item2_bad_gain_files_are_refused_in_one_line_exit_3(params, tmp_path, content, words):
    f = tmp_path / "g.json"
    (f.write_bytes if isinstance(content, bytes) else f.write_text)(content)
    with pytest.raises(GainError, match=words):
        load(f, params.fingerprint(), params.ddm.sample_period_s)
    p = subprocess.run([*CLI, "simulate", "--gains", str(f), "--duration", "0.1", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    line = _one_line_error(p)
    assert p.returncode == 3 and line.startswith("ddhcd simulate: gain set refused:") and \
        words in line


EXISTING = Path(__file__)  # a file that exists


@pytest.mark.parametrize("argv, code, words", [
    ([*CLI, "run", "--bus", "nocolon", "--gains", GAINS], 2, "expected INTERFACE:CHANNEL"),
    ([*CLI, "run", "--bus", "bogus:x", "--gains", GAINS], 2, "no interface 'bogus'"),
    ([*CLI, "run", "--bus", "udp_multicast:notanip", "--gains", GAINS], 2, "multicast group"),
    ([*CLI, "status", "--bus", "nocolon"], 2, "expected INTERFACE:CHANNEL"),
    ([*CLI, "status", "--bus", "udp_multicast:notanip"], 2, "multicast group"),
    ([*CLI, "gains", "show", "--bus", "bogus:x"], 2, "no interface 'bogus'"),
    ([*EMU, "run", "--bus", "nocolon"], 2, "expected INTERFACE:CHANNEL"),
    ([*CLI, "run", "--bus", "virtual:x", "--gains", GAINS, "--record", "out.xyz"], 2,
     "not '.xyz'"),
    ([*CLI, "run", "--bus", "virtual:x", "--gains", GAINS, "--record", "/nonexist/o.blf"], 2,
     "does not exist"),
    ([*CLI, "run", "--bus", "virtual:x", "--gains", GAINS, "--summary", "/nonexist/s.json"],
     2, "does not exist"),
    ([*CLI, "run", "--bus", "virtual:x", "--gains", GAINS, "--duration", "0.1",
      "--state-dir", "/proc/nonexist/sd"], 2, "state directory"),
    ([*CLI, "design", "-o", "/nonexist/g.json"], 2, "does not exist"),
    ([*CLI, "simulate", "--gains", GAINS, "--out", "/proc/nonexist/o"], 2, "cannot create"),
    ([*CLI, "gains", "keygen", "--out", str(EXISTING)], 2, "never overwritten"),
    ([*CLI, "gains", "upload", GAINS, "--bus", "virtual:x", "--timeout", "-1"], 2, "> 0"),
    ([*CLI, "simulate", "--gains", GAINS, "--duration", "-1"], 2, "> 0"),
    ([*CLI, "simulate", "--gains", GAINS, "--duration", "nan"], 2, "> 0"),
    ([*EMU, "run", "--bus", "virtual:x", "--duration", "nan"], 2, "> 0"),
    ([*CLI, "loopback", "--duration", "-1"], 2, "> 0"),
    ([*CLI, "config", "--config", "/"], 2, "is a directory"),
    ([*CLI, "config", "--config", sys.executable], 2, "not a text file"),
], ids=lambda v: " ".join(v[2:6]) if isinstance(v, list) else None)
def test_item2_clis_refuse_bad_arguments_in_one_line(argv, code, words, tmp_path, capsys,
                                                     monkeypatch):
    """In process (the same code path as the console scripts, without a Python start per
    case): an argparse refusal is SystemExit(2), any other one a returned exit code; no
    traceback either way, and the last line says what is wrong."""
    from ddhcd_rt.cli import main as ddhcd_main
    from plant_emulator.cli import main as emulator_main

    monkeypatch.chdir(tmp_path)
    main = emulator_main if argv[:3] == EMU else ddhcd_main
    try:
        rc = main(argv[3:])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    line = _one_line_error(subprocess.CompletedProcess(argv, rc, "", err))
    assert rc == code and words in line, (rc, line)


@pytest.mark.skipif(Path("/proc/net/can").exists(), reason="this kernel has CAN")
def test_item2_socketcan_without_kernel_can_is_one_line():
    for argv in ([*CLI, "run", "--bus", "socketcan:can0", "--gains", GAINS],
                 [*EMU, "run", "--bus", "socketcan:can0"],
                 [*CLI, "gains", "show", "--bus", "socketcan:can0"]):
        p = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "this kernel has no SocketCAN" in _one_line_error(p)


def test_item2_loopback_designs_for_a_config_that_changes_the_drive_or_the_weights(tmp_path):
    from ddhcd_rt.ops.loopback import _resolve_gains

    assert _resolve_gains(None, None, tmp_path) == default_gains_path()
    for name, text in (("weights", "[control]\nq_integral_position = 50.0\n"),
                       ("drive", "[cylinder]\nmass_kg = 2000.0\n")):
        f = tmp_path / f"{name}.toml"
        f.write_text(text)
        got = _resolve_gains(None, str(f), tmp_path)
        assert got != default_gains_path()
        doc = json.loads(got.read_text())
        params = load_params(f)
        assert doc["fingerprint"] == params.fingerprint()
        if name == "weights":  # same drive: the shipped set would load, but is not this one
            assert doc["fingerprint"] == DEFAULT["fingerprint"] and doc["id"] != DEFAULT["id"]
            assert doc["design"]["Q"][-2][-2] == 50.0


# -- item 4: the wire ---------------------------------------------------------------------------
def test_item4_no_two_messages_share_a_data_id_at_a_counter_value():
    ids = sorted(P.DATA_ID_BASE)
    assert set(ids) == {m.frame_id for m in P.Codec().db.messages
                        if any(s.name == "E2E_CRC" for s in m.signals)}
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            for c in range(16):
                assert P.data_id(a, c) != P.data_id(b, c), (hex(a), hex(b), c)
    used = [P.data_id(a, c) for a in ids for c in range(16)]
    assert len(used) == len(set(used)) and all(0 <= d <= 255 for d in used)


@pytest.mark.parametrize("src, dst", [(P.RIG_STATUS, P.PRESSURE), (P.CTRL_STATUS, P.SHAFT),
                                      (P.POSITION, P.PRESSURE)])
def test_item4_a_frame_of_one_message_never_passes_the_crc_of_another(src, dst):
    """RIG_STATUS bytes relabelled as PRESSURE passed the CRC when their DataIDs were
    (id + 17 c) mod 256 (0x201 and 0x101 are equal mod 256)."""
    codec = P.Codec()
    passed = 0
    for c in range(16):
        vals = {s.name: 0 for s in codec.message(src).signals
                if s.name not in ("E2E_CRC", "E2E_Counter")}
        m = codec.encode(src, vals, c)
        moved = can.Message(arbitration_id=dst, data=m.data, is_extended_id=False)
        try:
            codec.decode(moved)
            passed += 1
        except P.FrameError as exc:
            assert exc.kind in ("bad_crc", "decode_error")
    assert passed == 0


def test_item4_value_tables_are_the_dbcs():
    import cantools

    db = cantools.database.load_file(str(P.dbc_path()))

    def table(msg, sig):
        return {str(n): v for v, n in db.get_message_by_name(msg).get_signal_by_name(
            sig).choices.items()}

    assert table("CTRL_STATUS", "State") == P.STATE
    assert table("CTRL_STATUS", "Reason") == P.REASON and "non_finite" in P.REASON
    assert table("RIG_STATUS", "State") == P.RIG_STATE
    assert set(table("VALVE_CMD", "ModePiston0").values()) == \
        {P.MODE_WIRE[m] for m in (1, 0, -1)}
    assert table("POSITION", "AppliedSource") == P.SOURCE




# -- item 5: files and the service ---------------------------------------------------------------
def test_item5_links_in_the_state_dir_never_make_the_store_write_elsewhere(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    state = tmp_path / "state"
    store = GainStore(state)
    for name in ("active.json", "previous.json", "journal.jsonl",
                 ".active.json.tmp", ".previous.json.tmp"):
        (state / name).symlink_to(victim)
    store.commit(DEFAULT, "file", current=_doc(design_time_s=2.0))
    assert victim.read_text() == "precious\n"
    assert not (state / "active.json").is_symlink()  # the link itself was replaced
    assert json.loads((state / "active.json").read_text())["id"] == DEFAULT["id"]
    assert store.journal_errors and "journal.jsonl" in store.journal_errors[0]
    for name in ("active.json", "previous.json"):
        assert ((state / name).stat().st_mode & 0o777) == 0o600


def test_item5_a_state_dir_others_can_write_is_refused(tmp_path):
    d = tmp_path / "open"
    d.mkdir(mode=0o777)
    d.chmod(0o777)
    with pytest.raises(ConfigError, match="writable by group or others"):
        GainStore(d)
    (tmp_path / "link").symlink_to(tmp_path / "ok", target_is_directory=True)
    (tmp_path / "ok").mkdir(mode=0o700)
    with pytest.raises(ConfigError, match="symbolic link"):
        GainStore(tmp_path / "link")
    fresh = GainStore(tmp_path / "new" / "state")
    assert (fresh.dir.stat().st_mode & 0o777) == 0o700


# -- item 6: smaller defects --------------------------------------------------------------------
def test_item6_the_rod_pressure_reference_is_drawn_at_its_value(params, gains, monkeypatch,
                                                                tmp_path):
    import matplotlib.axes

    from ddhcd_rt.ops.simulate import plot, simulate

    lines = []
    orig = matplotlib.axes.Axes.axhline

    def axhline(self, y=0, *a, **k):
        lines.append((y, k.get("label")))
        return orig(self, y, *a, **k)

    monkeypatch.setattr(matplotlib.axes.Axes, "axhline", axhline)
    plot(simulate(params, gains, "hold", 0.2), str(tmp_path / "f.png"), "t")
    assert (params.control.rod_pressure_reference_pa / 1e5, "rod reference 40 bar") in lines
    assert params.control.rod_pressure_reference_pa == 40e5




def test_item6_transitions_keep_the_last_ones(params, gains):
    from ddhcd_rt.runtime.node import TRANSITIONS

    with can.Bus(interface="virtual", channel=uuid.uuid4().hex) as bus:
        node = ControllerNode(Controller(gains, 20, lambda t: 0.1, 40e5, 0.002), bus,
                              hil=default_params().hil, sample_period_s=0.002)
        S, R = P.State, P.Reason
        node.sup.set(S.RUN, R.none, 3)
        for k in range(4, 4 + 3 * TRANSITIONS):
            node.sup.set(S.HOLD if k % 2 else S.RUN, R.sample_timeout if k % 2 else R.none, k)
        s = node.summary()
    assert len(s.transitions) == len(s.transition_t) == TRANSITIONS
    assert s.transitions[-1][0] == 3 + 3 * TRANSITIONS   # the last, not the first
    assert s.first_run_sample == 3


def test_item6_a_set_the_loop_cannot_adopt_is_refused_and_the_loop_goes_on(params, gains):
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


def test_item6_ready_comes_on_its_own_descriptor_not_on_stdout(tmp_path):
    from ddhcd_rt.ops.loopback import spawn_ready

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




def test_item1_the_vcan_unit_needs_no_modprobe():
    """`ip link add ... type vcan` loads the module through the kernel's autoloader, so a
    machine without kmod verifies and runs the unit: it calls no modprobe at all (issue
    30, item 5: with CAP_NET_ADMIN alone it could not load a module anyway)."""
    text = (Path(__file__).resolve().parents[2] / "deploy" / "ddhcd-vcan.service").read_text()
    execs = [ln for ln in text.splitlines() if ln.startswith("Exec")]
    assert execs and not [ln for ln in execs if "modprobe" in ln]
    assert "ExecStart=/usr/sbin/ip link add dev vcan0 type vcan" in execs
