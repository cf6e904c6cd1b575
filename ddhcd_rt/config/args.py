"""What the command lines of ``ddhcd`` and ``plant-emulator`` share: the argument types
that refuse bad values at parse time, the result printer (strict JSON or a table), the
logging set-up (``-v``/``-q``, a journald-friendly format under systemd) and the one place
where errors become an exit code."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ddhcd_rt.core.errors import DdhcdError

#: the control laws a controller can be asked for (``control.law.Controller``): numpy-
#: free here, for the argument parsers and controller.toml
LAWS = ("auto", "compiled", "python")

# optional dependencies -> the extra that installs them
OPTIONAL = {"control": "design", "matplotlib": "design", "foxglove": "live",
            "distributed": "sweep", "dask": "sweep", "asammdf": "mf4"}


# -- argument types (argparse reports a bad value in one line, exit code 2) -----------------
def positive_float(text: str) -> float:
    """A finite number > 0 (durations, timeouts)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number > 0")
    return v


def positive_int(text: str) -> int:
    """An integer > 0 (counts)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0")
    return v


def nonneg_int(text: str) -> int:
    """An integer >= 0 (a latency in us, a priority)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return v


def cpu_index(text: str) -> int:
    """A CPU of this machine: 0 .. its count - 1."""
    import os

    v = nonneg_int(text)
    n = os.cpu_count() or 1
    if v >= n:
        raise argparse.ArgumentTypeError(f"{text!r}: this machine has CPUs 0..{n - 1}")
    return v


def port(text: str) -> int:
    """A TCP port: 1..65535, or 0 for a free one."""
    v = nonneg_int(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a port is 0..65535 (0: a free one)")
    return v


def bus_spec(text: str) -> str:
    """``INTERFACE:CHANNEL`` (checked for its form here; opening it may still fail)."""
    from ddhcd_rt.wire.bus import parse

    try:
        parse(text)
    except DdhcdError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--bus ")) from None
    return text


def _parent_exists(text: str) -> Path:
    p = Path(text)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: directory {str(parent)!r} does not exist")
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, expected a file name")
    return p


def out_file(text: str) -> str:
    """A file to write: its directory must exist."""
    _parent_exists(text)
    return text


def new_file(text: str) -> str:
    """A file to create that must not exist yet (never overwritten)."""
    if Path(text).exists():
        raise argparse.ArgumentTypeError(f"{text!r} exists; it is never overwritten (remove "
                                         "it first, or choose another name)")
    return out_file(text)


def log_file(text: str) -> str:
    """A python-can log to write: a format python-can writes, in a directory that exists."""
    from can.io.logger import MESSAGE_WRITERS

    suffixes = sorted(MESSAGE_WRITERS)
    suffix = Path(text).suffix.lower()
    if suffix not in suffixes:
        raise argparse.ArgumentTypeError(f"{text!r}: python-can writes {', '.join(suffixes)} "
                                         f"logs, not {suffix or 'a file without a suffix'!r}")
    if suffix == ".mf4":
        from ddhcd_rt.wire.mf4 import mf4_available

        if not mf4_available():
            raise argparse.ArgumentTypeError(
                f"{text!r}: MF4 is written through asammdf, which is not installed here "
                "(pip install 'ddhcd[mf4]')")
    return out_file(text)


def log_file_or_dir(text: str) -> str:
    """A python-can log to write (``log_file``), or a directory that exists, in which the
    run's log is kept as ``run-YYYYmmdd-HHMMSS.blf``."""
    if Path(text).is_dir():
        import time

        return str(Path(text) / time.strftime("run-%Y%m%d-%H%M%S.blf"))
    return log_file(text)


def out_dir(path: str | Path) -> Path:
    """Create an output directory (and its parents), or refuse with the reason."""
    from ddhcd_rt.core.errors import UsageError

    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create directory {str(p)!r}: {exc.strerror}") from None
    return p


def add_ready_fd(p: argparse.ArgumentParser, *, start: bool = False) -> None:
    """``--ready-fd N``: the process writes ``READY`` to descriptor N when it is ready;
    with ``start``, ``--start-fd N`` too: then its loop waits for a byte on N."""
    p.add_argument("--ready-fd", type=int, default=None, metavar="N",
                   help="write READY to this file descriptor once ready (for a supervisor "
                        "that starts the process; systemd gets READY=1 instead)")
    if start:
        p.add_argument("--start-fd", type=int, default=None, metavar="N",
                       help="after READY, start the loop only on one byte from this file "
                            "descriptor (a supervisor that starts several processes at "
                            "once); it closed without one: end without running")


# -- progress --------------------------------------------------------------------------------
def progress(items: Any, *, desc: str, unit: str = "it", quiet: bool = False,
             total: int | None = None) -> Any:
    """``items`` with a progress bar on stderr (tqdm) for a long command (``total`` for an
    iterator without a length); the items as they are with ``quiet`` (``--json``) or when
    stderr is not a terminal (a service, a pipe, CI), so nothing but the result is ever
    written there."""
    if quiet or not sys.stderr.isatty():
        return items
    from tqdm import tqdm

    # (items None: a bar that the caller advances, or None where there is no terminal)
    return tqdm(items, desc=desc, unit=unit, leave=False, total=total)


# -- results ---------------------------------------------------------------------------------
def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None: strict JSON (RFC 8259) has no
    NaN or Infinity, and a bare NaN breaks every reader that is not Python's."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def dumps(data: Any) -> str:
    """Strict JSON, sorted and indented (non-finite numbers become null)."""
    return json.dumps(json_safe(data), indent=2, sort_keys=True, allow_nan=False)


def print_result(data: dict[str, Any], as_json: bool) -> None:
    """JSON (sorted, indented) or an aligned key/value table."""
    if as_json:
        print(dumps(data))
        return
    for k, v in data.items():
        if isinstance(v, dict):
            print(f"{k}:")
            for kk, vv in v.items():
                print(f"  {kk:32s} {vv:.6g}" if isinstance(vv, float) else f"  {kk:32s} {vv}")
        else:
            print(f"{k:34s} {v:.6g}" if isinstance(v, float) else f"{k:34s} {v}")


def write_summary(summary: dict[str, Any], path: str | None) -> None:
    """A node's end-of-run summary: to ``path`` if given, else to stdout (JSON)."""
    text = dumps(summary)
    if path:
        Path(path).write_text(text + "\n")
    else:
        print(text)


# -- logging --------------------------------------------------------------------------------
#: the environment variable that puts the logger's name into every line (the tools that
#: read a node's log by the module it came from set it: the fault runner)
LOG_NAMES_ENV = "DDHCD_LOG_NAMES"


class _Prefix(logging.Formatter):
    """``PROG: message`` (``ddhcd run: gain set ab12 ...``): the process, as a user knows
    it, not the module path. A library's line keeps its logger's name after the process
    (``ddhcd status can.kvaser: ...``: it is the library's); with ``names`` every line
    has it (``-v``, or $DDHCD_LOG_NAMES=1)."""

    OWN = ("ddhcd_rt", "plant_emulator", "__main__")

    def __init__(self, prog: str, names: bool) -> None:
        super().__init__("%(message)s")
        self.prog, self.names = prog, names

    def prefix(self, record: logging.LogRecord) -> str:
        own = record.name.split(".")[0] in self.OWN
        return f"{self.prog} {record.name}: " if self.names or not own else f"{self.prog}: "

    def format(self, record: logging.LogRecord) -> str:
        return self.prefix(record) + super().format(record)


class _JournalFormatter(_Prefix):
    """Under systemd (stderr connected to the journal: $JOURNAL_STREAM) a line starts with
    its syslog priority, ``<6>``, which journald takes as the level; no time stamp (the
    journal has its own)."""

    PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
                logging.CRITICAL: 2}

    def format(self, record: logging.LogRecord) -> str:
        return f"<{self.PRIORITY.get(record.levelno, 6)}>{super().format(record)}"


class _Stderr(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when a line is written (tests replace it)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self):  # noqa: ANN201
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:  # noqa: ANN001
        pass


def add_verbosity(p: argparse.ArgumentParser) -> None:
    """``-v``/``-q``: more or less on stderr (default: state changes and refusals);
    ``--version``: the installed package's."""
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log lines")
    p.add_argument("-q", "--quiet", action="count", default=0, help="fewer log lines")
    p.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")


def package_version() -> str:
    """The installed ddhcd's version (``unknown`` when it runs from a checkout that was
    never installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ddhcd")
    except PackageNotFoundError:
        return "unknown"


def finish_parser(ap: argparse.ArgumentParser, sub: argparse._SubParsersAction) -> None:
    """What every subcommand takes besides its own options: ``-v``/``-q`` after it too
    (``ddhcd run -v``; given there, they count from there), a description (its help line
    where it has none)."""
    for name, p in sub.choices.items():
        if p.description is None:
            p.description = next((a.help for a in sub._choices_actions if a.dest == name),
                                 None)
        p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="more log lines")
        p.add_argument("-q", "--quiet", action="count", default=argparse.SUPPRESS,
                       help="fewer log lines")
        _add_bus_option(p)
        _standard_help(p)


#: the reference names (``control.references.NAMES``, which needs numpy: here so that
#: ``--help`` stays light; a unit test keeps the two equal)
REFERENCE_NAMES = ("sine", "move", "step", "trapezoid", "hold")

#: the help of the options many commands share, where a command gave none
STANDARD_HELP = {
    "--config": "a TOML config file (default: the built-in parameters; docs/operations.md, "
                "\"Configuration\")",
    "--json": "print the result as JSON (sorted keys) instead of the table",
    "--bus": "INTERFACE:CHANNEL, the python-can way (socketcan:can0, "
             "udp_multicast:239.255.10.20, pcan:PCAN_USBBUS1)",
    "--reference": f"{', '.join(REFERENCE_NAMES)}, or a CSV file t_s,position_m",
    "--gains": "a gain file (ddhcd design -o writes one; the shipped set is "
               "ddhcd_rt/data/gains_default.json)",
    "--out": "where to write (a directory where the command writes several files)",
}


def _standard_help(root: argparse.ArgumentParser) -> None:
    for p in all_parsers(root):
        for a in p._actions:
            if a.help is None:
                a.help = next((STANDARD_HELP[o] for o in a.option_strings
                               if o in STANDARD_HELP), None)


def all_parsers(p: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """``p`` and the parser of every subcommand below it, nested ones too."""
    yield p
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for child in a.choices.values():
                yield from all_parsers(child)


def add_wire_time(p: argparse.ArgumentParser, help_text: str) -> None:
    """``--wire-time BIT_S`` (``--bitrate``, its old name): the emulated time of a classic
    CAN bus at that rate, not an adapter's bit rate (``--bus-option bitrate=N``)."""
    p.add_argument("--wire-time", "--bitrate", dest="bitrate", type=positive_int,
                   default=None, metavar="BIT_S", help=help_text)


def _add_bus_option(root: argparse.ArgumentParser) -> None:
    """``--bus-option KEY=VALUE`` beside every ``--bus`` (in nested subcommands too)."""
    for p in all_parsers(root):
        if not any("--bus" in a.option_strings for a in p._actions) or any(
                "--bus-option" in a.option_strings for a in p._actions):
            continue
        p.add_argument("--bus-option", action="append", type=bus_option, default=[],
                       metavar="KEY=VALUE",
                       help="a python-can keyword argument for the bus's interface, e.g. "
                            "bitrate=1000000 for a real adapter (repeatable; python-can's "
                            "~/.canrc and CAN_* variables are read too)")


def bus_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> (key, value): an integer, a float, true/false, or the text."""
    key, sep, raw = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE, e.g. bitrate=500000")
    value: Any = raw
    for conv in (int, float):
        try:
            value = conv(raw)
            break
        except ValueError:
            continue
    else:
        value = {"true": True, "false": False}.get(raw.lower(), raw)
    return key, value


def setup_logging(verbose: int = 0, quiet: int = 0, prog: str = "ddhcd") -> None:
    """Log lines to stderr, ``PROG: message`` (``_Prefix``); stdout stays for a command's
    result."""
    level = min(max(logging.INFO - 10 * verbose + 10 * quiet, logging.DEBUG), logging.CRITICAL)
    names = bool(verbose) or os.environ.get(LOG_NAMES_ENV) == "1"
    handler = _Stderr()
    fmt = _JournalFormatter if os.environ.get("JOURNAL_STREAM") else _Prefix
    handler.setFormatter(fmt(prog, names))
    root = logging.getLogger()
    # replace an earlier set-up of ours (a command run twice in one process), keep others'
    root.handlers[:] = [h for h in root.handlers if not isinstance(h, _Stderr)] + [handler]
    root.setLevel(level)
    # the libraries' own chatter (python-can's interfaces say their configuration,
    # can-isotp each flow-control timeout, numexpr its thread count) only with -v:
    # their warnings still come
    for name in NOISY_LIBRARIES:
        logging.getLogger(name).setLevel(level if verbose else max(level, logging.WARNING))


#: libraries whose INFO lines are theirs, not the command's
NOISY_LIBRARIES = ("can", "isotp", "numexpr", "numba", "distributed", "asammdf")


# -- errors -> exit codes ----------------------------------------------------------------------
def dispatch(prog: str, args: Any) -> int:
    """Run a parsed subcommand. Every :class:`DdhcdError` ends it with one line on stderr
    and its class's exit code; a missing optional dependency names the extra to install
    (exit 4); an operating-system error on a file or device is one line, exit 1. Anything
    else is a bug and keeps its traceback."""
    name = " ".join(str(w) for w in (prog, getattr(args, "cmd", None),
                                     getattr(args, "action", None)) if w)
    setup_logging(getattr(args, "verbose", 0), getattr(args, "quiet", 0), name)
    try:
        if getattr(args, "bus_option", None):
            from ddhcd_rt.wire.bus import set_bus_options

            set_bus_options(dict(args.bus_option))
        rc = args.func(args)
        sys.stdout.flush()  # here, where a closed pipe is caught, not at the exit
        return rc
    except BrokenPipeError:
        # the reader went away (``| head``): nothing more to say to it, and no traceback;
        # stdout to /dev/null so the interpreter's own flush at exit finds no pipe either
        with contextlib.suppress(AttributeError, OSError, ValueError):  # no file: a capture
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # as a shell reports a command that SIGPIPE ended
    except DdhcdError as exc:
        print(f"{name}: {exc.what}: {exc}", file=sys.stderr)
        return exc.exit_code
    except ModuleNotFoundError as exc:
        extra = OPTIONAL.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(f"{name}: needs {exc.name}: pip install 'ddhcd[{extra}]'", file=sys.stderr)
        return 4
    except OSError as exc:
        where = f" {exc.filename!r}" if exc.filename else ""
        print(f"{name}: error:{where} {exc.strerror or exc}", file=sys.stderr)
        return 1


def add_rig_options(p: argparse.ArgumentParser) -> None:
    """The options that make the emulated rig differ from its model (docs/model.md):
    ``--sensors``, ``--seed``, ``--specimen`` and ``--chamber-fault``."""
    g = p.add_argument_group("the rig (plant emulator), not its model")
    g.add_argument("--sensors", choices=("default", "ideal"), default="default",
                   help="the rig's sensors: [sensors] of the config (noise, lag, offsets, "
                        "resolution), or ideal (the true signals)")
    g.add_argument("--seed", type=nonneg_int, default=0, metavar="N",
                   help="the sensor noise's seed (a run repeats)")
    g.add_argument("--specimen", metavar="SEED|FILE", default=None,
                   help="the rig's own parameters: drawn from the tolerance bands for an "
                        "integer seed, or set by a TOML file (config sections and "
                        "[chambers]); the controller never reads them")
    g.add_argument("--chamber-fault", action="append", default=[],
                   metavar="BANK:INDEX:KIND[=VALUE][@T_S]",
                   help="a chamber fault from T_S on (repeatable): BANK piston|rod, INDEX "
                        "0-based, KIND lpv-stuck-open | hpv-stuck-closed | slow[=FACTOR] | "
                        "leaking[=M3_PER_S_PA]")
