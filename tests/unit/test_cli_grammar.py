"""One CLI grammar: ``--version``, a bare command prints its help, ``-v``/``-q`` after
the subcommand too, a closed pipe ends a command quietly, a vendor interface without its
driver is one line that says so, and a file named once in its error."""

from __future__ import annotations

import argparse
import logging

import pytest

from ddhcd_rt.cli import main
from ddhcd_rt.config.args import all_parsers, dispatch
from ddhcd_rt.core.errors import BusError
from ddhcd_rt.wire.bus import open_bus
from plant_emulator.cli import main as emulator_main


@pytest.mark.parametrize(("entry", "prog"), [(main, "ddhcd"), (emulator_main, "plant-emulator")])
def test_version_and_a_bare_command(entry, prog, capsys):
    with pytest.raises(SystemExit) as e:
        entry(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"{prog} ")
    assert entry([]) == 0                      # a bare command: its help, not an error
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {prog}") and "--version" in out


def test_verbosity_after_the_subcommand(capsys):
    assert main(["protocol", "--bus-load", "-v"]) == 0
    assert logging.getLogger().level == logging.DEBUG
    assert main(["protocol", "--bus-load", "-qq"]) == 0
    assert logging.getLogger().level == logging.ERROR
    assert main(["-v", "protocol", "--bus-load"]) == 0   # before it, as ever
    assert logging.getLogger().level == logging.DEBUG
    # python-can's own INFO lines only with -v
    assert main(["protocol", "--bus-load"]) == 0
    assert logging.getLogger("can").getEffectiveLevel() == logging.WARNING


def test_every_subcommand_has_a_description(capsys):
    from ddhcd_rt.cli import build_parser

    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    assert all(p.description for p in sub.choices.values()), \
        [n for n, p in sub.choices.items() if not p.description]


def test_a_closed_pipe_ends_quietly(capsys):
    def writes_to_a_reader_gone(args):
        raise BrokenPipeError(32, "Broken pipe")

    args = argparse.Namespace(cmd="config", func=writes_to_a_reader_gone)
    assert dispatch("ddhcd", args) == 141
    assert capsys.readouterr().err == ""


def test_a_vendor_interface_without_its_driver_is_a_bus_error():
    """python-can's kvaser interface without Kvaser's canlib fails on a NameError; with
    it and no device, on a CanError: either way one line naming the bus."""
    with pytest.raises(BusError, match="kvaser:0"):
        open_bus("kvaser:0")


def test_a_missing_gain_file_is_named_once(capsys):
    assert main(["run", "--gains", "/nonexistent/g.json", "--bus", "virtual:grammar"]) == 3
    err = capsys.readouterr().err
    assert err.count("/nonexistent/g.json") == 1, err


def test_bus_options_reach_python_can_and_the_own_keys_stay_ddhcds():
    """``--bus-option KEY=VALUE``: typed (int, float, bool, text) and handed to the
    interface of every bus the process opens; what --bus and ddhcd set is refused."""
    from ddhcd_rt.config.args import bus_option
    from ddhcd_rt.wire import bus as B

    assert bus_option("bitrate=1000000") == ("bitrate", 1000000)
    assert bus_option("data_bitrate=2e6") == ("data_bitrate", 2e6)
    assert bus_option("fd=TRUE") == ("fd", True)
    assert bus_option("device=PCAN_USBBUS1") == ("device", "PCAN_USBBUS1")
    for bad in ("bitrate", "=5", "two words=1"):
        with pytest.raises(argparse.ArgumentTypeError, match="KEY=VALUE"):
            bus_option(bad)
    try:
        B.set_bus_options({"receive_own_messages": True})
        with open_bus("virtual:grammar-options") as bus:
            assert bus.receive_own_messages is True
        with pytest.raises(BusError, match="channel"):
            B.set_bus_options({"channel": "other"})
    finally:
        B.set_bus_options({})
    with open_bus("virtual:grammar-options") as bus:
        assert bus.receive_own_messages is False


def test_every_command_with_a_bus_takes_bus_options(capsys):
    from ddhcd_rt.cli import build_parser

    with_bus = [p for p in all_parsers(build_parser())
                if any("--bus" in a.option_strings for a in p._actions)]
    assert len(with_bus) >= 6
    assert all(any("--bus-option" in a.option_strings for a in p._actions)
               for p in with_bus), [p.prog for p in with_bus]


def test_wire_time_is_the_emulated_bus_and_bitrate_its_old_name():
    from ddhcd_rt.cli import build_parser
    from plant_emulator.cli import build_parser as emulator_parser

    ap = build_parser()
    assert ap.parse_args(["loopback", "--wire-time", "500000"]).bitrate == 500000
    assert ap.parse_args(["loopback", "--bitrate", "250000"]).bitrate == 250000
    ep = emulator_parser()
    assert ep.parse_args(["run", "--bus", "virtual:x", "--wire-time", "1000000"]
                         ).bitrate == 1000000


def test_the_shared_options_say_what_they_take():
    """--config, --json, --bus, --reference, --gains, --out have a help line wherever they
    appear, and --reference names every reference there is."""
    from ddhcd_rt.cli import build_parser
    from ddhcd_rt.config.args import REFERENCE_NAMES
    from ddhcd_rt.control.references import NAMES

    assert set(REFERENCE_NAMES) == set(NAMES)

    shared = ("--config", "--json", "--bus", "--reference", "--gains", "--out")
    for p in all_parsers(build_parser()):
        for a in p._actions:
            if set(a.option_strings) & set(shared):
                assert a.help, (p.prog, a.option_strings)
                if "--reference" in a.option_strings:
                    assert all(n in a.help for n in NAMES), (p.prog, a.help)


def test_log_lines_begin_with_the_process_not_the_module(capsys, monkeypatch):
    """``ddhcd run: message``; a library's line keeps its logger's name (it is the
    library's); -v, or $DDHCD_LOG_NAMES=1, puts the module into every line; under the
    journal each line starts with its priority."""
    from ddhcd_rt.config.args import LOG_NAMES_ENV, setup_logging

    monkeypatch.delenv(LOG_NAMES_ENV, raising=False)
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    setup_logging(0, 0, "ddhcd run")
    logging.getLogger("ddhcd_rt.runtime.gain_server").warning("gain uploads refused: x")
    logging.getLogger("can.kvaser").warning("Kvaser canlib is unavailable.")
    assert capsys.readouterr().err.splitlines() == [
        "ddhcd run: gain uploads refused: x",
        "ddhcd run can.kvaser: Kvaser canlib is unavailable."]
    monkeypatch.setenv(LOG_NAMES_ENV, "1")
    setup_logging(0, 0, "ddhcd run")
    logging.getLogger("ddhcd_rt.runtime.gain_server").warning("y")
    assert capsys.readouterr().err == "ddhcd run ddhcd_rt.runtime.gain_server: y\n"
    monkeypatch.delenv(LOG_NAMES_ENV)
    monkeypatch.setenv("JOURNAL_STREAM", "8:1234")
    setup_logging(0, 0, "ddhcd run")
    logging.getLogger("ddhcd_rt.runtime.node").info("sample 5: RUN -> HOLD (e2e_error)")
    assert capsys.readouterr().err == "<6>ddhcd run: sample 5: RUN -> HOLD (e2e_error)\n"
