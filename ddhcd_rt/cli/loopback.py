"""``ddhcd loopback``: the controller and the plant emulator as two processes on one bus;
with ``--fault``, on two buses joined by a gateway that injects the fault; with
``--stress``, with a CPU-bound process on the other core."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time

from ddhcd_rt.config.args import (
    LAWS,
    add_rig_options,
    add_wire_time,
    bus_spec,
    log_file_or_dir,
    positive_float,
    print_result,
    progress,
)
from ddhcd_rt.core.errors import UsageError

log = logging.getLogger(__name__)


def run(args: argparse.Namespace) -> int:
    if args.with_floor and (args.timing_floor or args.lockstep or args.fault):
        raise UsageError("--with-floor judges a real-time run of the law against a floor "
                         "run: not with --timing-floor, --lockstep or --fault")
    if args.fault and args.timing_floor:
        raise UsageError("--timing-floor times the loop without its law; a fault run needs "
                         "the law (its recovery is what it measures): drop one")
    if args.fault:
        return _faults(args)
    from ddhcd_rt.ops.harness import CpuBurner
    from ddhcd_rt.ops.loopback import loopback, summary_lines, verdict

    on_tty = not args.json and sys.stderr.isatty()
    rig = {k: getattr(args, k) for k in ("sensors", "seed", "specimen", "chamber_fault")}
    wire = ("--wire-time", str(args.bitrate)) if args.bitrate else ()
    ctl_args = ("--no-health",) if args.no_health else ()
    if args.law:
        ctl_args = (*ctl_args, "--law", args.law)
    with CpuBurner(args.stress) as burner:
        out = loopback(bus=args.bus, duration_s=args.duration or 10.0,
                       reference=args.reference, lockstep=args.lockstep,
                       gains_path=args.gains, config=args.config, offline=not args.no_offline,
                       extra_rig_args=wire,
                       extra_ctl_args=(("--record", args.record) if args.record else ())
                       + ctl_args,
                       shape=args.shape, timing_floor=args.timing_floor,
                       watch=(lambda bus: _Progress(bus, args.duration or 10.0))
                       if on_tty else None, rig=rig)
        if args.with_floor:   # the same run without the law, right after it
            from ddhcd_rt.ops.loopbench import with_floor

            floor = loopback(bus=args.bus, duration_s=args.duration or 10.0,
                             reference=args.reference, gains_path=args.gains,
                             config=args.config, offline=False, extra_rig_args=wire,
                             extra_ctl_args=ctl_args, shape=args.shape, timing_floor=True,
                             rig=rig)
            out = with_floor(out, floor)
    if burner is not None:
        out["stress"] = burner
    if args.record:
        out["record"] = args.record
    if args.json:
        print_result(out, True)
    else:
        print("\n".join(summary_lines(out)))
    # 0: worked and met its targets; MISSED_TARGET_EXIT: worked, missed one (the verdict
    # says which, docs/protocol.md, "What a loopback run is judged by"); 1: did not work
    return verdict(out)[1]


def _faults(args: argparse.Namespace) -> int:
    from ddhcd_rt.ops.faults import KINDS, Fault, format_table, run_fault

    if args.fault != "all" and args.fault not in KINDS:  # checked here: --help stays light
        raise UsageError(f"--fault: invalid choice: {args.fault!r} (choose from "
                         f"{', '.join(KINDS)}, all)")

    if args.lockstep:
        raise UsageError("--fault runs in real time (the faults are about timing): "
                         "drop --lockstep")
    kinds = KINDS if args.fault == "all" else (args.fault,)
    faults = [Fault(k, start_sample=args.fault_start, window_s=args.fault_window)
              for k in kinds]  # all checked before the first run
    rows = [run_fault(f, bus=args.bus, duration_s=args.duration or 3.0,
                      gains_path=args.gains, config=args.config)
            for f in progress(faults, desc="faults", unit="fault", quiet=args.json)]
    if args.json:
        print(json.dumps(rows if args.fault == "all" else rows[0], indent=2, sort_keys=True))
    else:
        print(format_table(rows))
    return 0 if all(r["recovered"] and not r["crashed"] for r in rows) else 1


class _Progress:
    """A progress line on stderr while the nodes run (a terminal only): seconds of the
    run, the rig's samples and how many of them idled, the controller's state, from the
    nodes' own status and info frames (a passive listener: ``ddhcd status``'s)."""

    def __init__(self, bus: str, duration_s: float) -> None:
        self.bus, self.duration_s = bus, duration_s
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loopback-progress",
                                        daemon=True)

    def __enter__(self) -> _Progress:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._halt.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        from tqdm import tqdm

        from ddhcd_rt.core.errors import BusError
        from ddhcd_rt.ops.status import StatusListener
        from ddhcd_rt.wire import protocol as proto
        from ddhcd_rt.wire.bus import MalformedFrame, open_bus

        try:
            bus = open_bus(self.bus, receive_ids=proto.STATUS_FRAMES)
        except BusError:  # a progress line is not worth a failed run
            return
        heard = StatusListener(bus)
        bar = tqdm(total=round(self.duration_s, 1), unit="s", desc="loopback", leave=False,
                   bar_format="{desc}: {n:.0f}/{total:.0f} s |{bar}| {postfix}")
        t0 = time.monotonic()
        try:
            while not self._halt.is_set():
                try:
                    m = bus.recv(timeout=0.25)
                except MalformedFrame:
                    continue
                if m is not None:
                    heard.feed(m)
                rig, ctl = heard.nodes["rig"], heard.nodes["controller"]
                bar.n = min(time.monotonic() - t0, bar.total)
                bar.set_postfix_str(f"samples {rig.get('samples', 0)}, idled "
                                    f"{rig.get('idled_samples', 0)}, controller "
                                    f"{ctl.get('state', '-')}", refresh=False)
                bar.refresh()
        finally:
            bar.close()
            bus.shutdown()


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("loopback", help="controller + plant emulator on one bus (the main job)")
    p.add_argument("--bus", default=None, metavar="INTERFACE:CHANNEL", type=bus_spec,
                   help="default: socketcan:vcan0 where it is up, else udp_multicast")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="wall seconds of the run, real time (default 10; 3 per fault "
                        "with --fault)")
    p.add_argument("--reference", default=None)
    p.add_argument("--shape", action="store_true",
                   help="play a reference that asks more flow than the banks deliver slower")
    p.add_argument("--lockstep", action="store_true",
                   help="the rig advances when the command arrives (deterministic)")
    p.add_argument("--gains", default=None, metavar="GAINS.json",
                   help="default: the shipped gains for the default parameters")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--no-offline", action="store_true",
                   help="skip the offline run of the same reference")
    p.add_argument("--fault", default=None, metavar="KIND|all",
                   help="inject a fault between the nodes (a gateway joins two buses); "
                        "'all': each in turn, one row each")
    p.add_argument("--fault-start", type=int, default=500, metavar="SAMPLE",
                   help="the rig's sample at which the fault begins (default 500)")
    p.add_argument("--fault-window", type=positive_float, default=0.5, metavar="S",
                   help="how long the fault lasts, s (default 0.5)")
    add_wire_time(p, "give the bus the time of a classic CAN bus at BIT_S bit/s: every "
                     "frame serialised for its worst-case bit time, arbitration by id "
                     "(played by the emulator: plant-emulator run --wire-time; a real "
                     "adapter's bit rate is --bus-option bitrate=N of ddhcd run)")
    p.add_argument("--record", metavar="LOG|DIR", type=log_file_or_dir,
                   help="keep the run's frames, both directions, as the controller hears "
                        "them (.asc, .blf, .log, .mf4 by the extension; a directory: "
                        "DIR/run-<time>.blf; the JSON's 'record' names the file; ddhcd plot "
                        "LOG draws it)")
    p.add_argument("--stress", action="store_true",
                   help="load the other core with a CPU-bound process during the run")
    p.add_argument("--timing-floor", action="store_true",
                   help="the controller leaves its law out and commands every sample idle: "
                        "the timing figures are then the floor this machine and bus give "
                        "any control law (no tracking, no offline run)")
    p.add_argument("--with-floor", action="store_true",
                   help="then the same run with --timing-floor: the timing targets become "
                        "the ratios law/floor of ddhcd bench --loop, judged with the "
                        "tracking ones")
    p.add_argument("--law", choices=LAWS, default=None,
                   help="the controller's control law (ddhcd run --law; the JSON's 'law' "
                        "says which ran)")
    p.add_argument("--no-health", action="store_true",
                   help="the controller without its chamber health monitor (its time "
                        "compared)")
    p.add_argument("--json", action="store_true")
    add_rig_options(p)
    p.set_defaults(func=run)
