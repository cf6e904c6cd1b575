"""Bad input, a hostile bus and smaller defects found by trying the product as a new user
and an attacker would, in process: bad arguments refused in one line; the E2E DataIDs;
the state directory; the transitions kept. The refusals through the commands and the
running nodes are in tests/integration/test_refusals.py."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest
from helpers import CLI, DEFAULT, EMU, GAINS, doc, one_line_error

from ddhcd_rt.config.params import default_params, load_params
from ddhcd_rt.control.gains import default_gains_path
from ddhcd_rt.control.law import Controller
from ddhcd_rt.core.errors import ConfigError
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.wire import protocol as P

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
def test_clis_refuse_bad_arguments_in_one_line(argv, code, words, tmp_path, capsys,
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
    line = one_line_error(subprocess.CompletedProcess(argv, rc, "", err))
    assert rc == code and words in line, (rc, line)


def test_loopback_designs_for_a_config_that_changes_the_drive_or_the_weights(tmp_path):
    from ddhcd_rt.ops.harness import resolve_gains

    assert resolve_gains(None, None, tmp_path) == default_gains_path()
    for name, text in (("weights", "[control]\nq_integral_position = 50.0\n"),
                       ("drive", "[cylinder]\nmass_kg = 2000.0\n")):
        f = tmp_path / f"{name}.toml"
        f.write_text(text)
        got = resolve_gains(None, str(f), tmp_path)
        assert got != default_gains_path()
        doc = json.loads(got.read_text())
        params = load_params(f)
        assert doc["fingerprint"] == params.fingerprint()
        if name == "weights":  # same drive: the shipped set would load, but is not this one
            assert doc["fingerprint"] == DEFAULT["fingerprint"] and doc["id"] != DEFAULT["id"]
            assert doc["design"]["Q"][-2][-2] == 50.0


# -- the wire ---------------------------------------------------------------------------
def test_no_two_messages_share_a_data_id_at_a_counter_value():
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
def test_a_frame_of_one_message_never_passes_the_crc_of_another(src, dst):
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


def test_value_tables_are_the_dbcs():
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


# -- files and the service ---------------------------------------------------------------
def test_links_in_the_state_dir_never_make_the_store_write_elsewhere(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    state = tmp_path / "state"
    store = GainStore(state)
    for name in ("active.json", "previous.json", "journal.jsonl",
                 ".active.json.tmp", ".previous.json.tmp"):
        (state / name).symlink_to(victim)
    store.commit(DEFAULT, "file", current=doc(design_time_s=2.0))
    assert victim.read_text() == "precious\n"
    assert not (state / "active.json").is_symlink()  # the link itself was replaced
    assert json.loads((state / "active.json").read_text())["id"] == DEFAULT["id"]
    assert store.journal_errors and "journal.jsonl" in store.journal_errors[0]
    for name in ("active.json", "previous.json"):
        assert ((state / name).stat().st_mode & 0o777) == 0o600


def test_a_state_dir_others_can_write_is_refused(tmp_path):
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


# -- smaller defects --------------------------------------------------------------------
def test_the_rod_pressure_reference_is_drawn_at_its_value(params, gains, monkeypatch,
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
    ref_bar = params.control.rod_pressure_reference_pa / 1e5
    assert (ref_bar, f"rod reference {ref_bar:g} bar") in lines


def test_transitions_keep_the_last_ones(params, gains):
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


def test_the_vcan_unit_needs_no_modprobe():
    """`ip link add ... type vcan` loads the module through the kernel's autoloader, so a
    machine without kmod verifies and runs the unit: it calls no modprobe at all (with
    CAP_NET_ADMIN alone it could not load a module anyway)."""
    text = (Path(__file__).resolve().parents[2] / "deploy" / "ddhcd-vcan.service").read_text()
    execs = [ln for ln in text.splitlines() if ln.startswith("Exec")]
    assert execs and not [ln for ln in execs if "modprobe" in ln]
    assert "ExecStart=/usr/sbin/ip link add dev vcan0 type vcan" in execs
