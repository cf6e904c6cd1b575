"""``plant-emulator``: the DDM test rig in software.

Subcommands: ``openloop`` (run the rig with fixed decisions), ``bench`` (speed and
accuracy of the plant core), ``run`` (the rig on a CAN bus).
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from ddhcd_rt.config.args import (
    add_ready_fd,
    add_rig_options,
    add_verbosity,
    add_wire_time,
    bus_spec,
    cpu_index,
    dispatch,
    finish_parser,
    nonneg_int,
    out_file,
    positive_float,
    positive_int,
)
from ddhcd_rt.config.params import load_params

log = logging.getLogger(__name__)


def _fraction(text: str) -> float:
    """A number in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: must lie in [0, 1]")
    return v


def _sequence(text: str) -> tuple[str, ...]:
    """``pump,idle,motor``: one chamber's strokes, a revolution each."""
    seq = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in seq if t not in ("pump", "idle", "motor")]
    if bad or not seq:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a comma-separated list of "
                                         "pump, idle, motor")
    return seq


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML file overriding any subset of the "
                                                    "default parameters")


def _print(data: dict[str, Any], as_json: bool) -> None:
    from ddhcd_rt.config.args import print_result

    print_result(data, as_json)


def cmd_openloop(args: argparse.Namespace) -> int:
    from plant_emulator.openloop import run_openloop, stroke_sequence_trace

    params = load_params(args.config)
    res = run_openloop(params, args.piston, args.rod, args.fraction, args.duration,
                       hold_s=args.hold)
    _print(res.summary(), args.json)
    if args.plot:
        from plant_emulator.plots import plot_openloop

        asked = (f"--piston {args.piston} --rod {args.rod} --fraction {args.fraction:g} "
                 f"--duration {args.duration:g}" + (f" --hold {args.hold:g}" if args.hold
                                                    else ""))
        seq = args.sequence or res.chamber_sequence
        plot_openloop(args.plot, stroke_sequence_trace(params, seq), res, params, asked,
                      sequence=seq, of_the_run=args.sequence is None)
        log.info("plot written to %s", args.plot)
    return 0


#: gauge pressures (bar) of the effective bulk modulus table (docs/model.md)
BETA_AT_BAR = (0.0, 1.0, 5.0, 25.0, 50.0, 100.0)


def cmd_beta(args: argparse.Namespace) -> int:
    """The effective bulk modulus (bar) of the chamber oil and of the cylinder side's at
    the table's gauge pressures; ``--plot``: beta(p) drawn (docs/img/beta.png)."""
    from ddhcd_rt.core.physics import bulk_modulus

    params = load_params(args.config)
    o = params.oil

    def beta_bar(bf: float, p_bar: float) -> float:
        return bulk_modulus(p_bar * 1e5 + o.atmospheric_pressure_pa, bf, o.air_fraction,
                            o.air_reference_pressure_pa, o.air_polytropic_exponent) / 1e5

    _print({"gauge_pressure_bar": list(BETA_AT_BAR),
            "chambers_bar": [round(beta_bar(params.ddm.bulk_modulus_max_pa, p))
                             for p in BETA_AT_BAR],
            "cylinder_side_bar": [round(beta_bar(params.cylinder.bulk_modulus_max_pa, p))
                                  for p in BETA_AT_BAR]}, args.json)
    if args.plot:
        from plant_emulator.plots import plot_beta

        plot_beta(args.plot, params)
        log.info("plot written to %s", args.plot)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from plant_emulator.openloop import bench

    params = load_params(args.config)
    _print(bench(params, model_seconds=args.seconds, reference_seconds=args.reference_seconds,
                 quiet=args.json, repeats=args.repeats),
           args.json)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.args import write_summary
    from ddhcd_rt.wire.bus import open_bus
    from ddhcd_rt.wire.protocol import CTRL_TO_RIG
    from plant_emulator.rig import RigNode

    overrides = {"ddm": {"speed_rpm": args.speed_rpm}} if args.speed_rpm else None
    params = load_params(args.config, overrides)
    if args.rt_priority or args.cpu is not None or args.cpu_latency is not None:
        from ddhcd_rt.core.rt import realtime_setup

        log.info("real-time: %s", realtime_setup(args.rt_priority or None, args.cpu,
                                                 cpu_latency_us=args.cpu_latency))
    from plant_emulator.specimen import rig_setup

    rig = rig_setup(args, params)
    # the bus opens after the warm-up (the compiled kernel loaded)
    node = RigNode(params, lambda: open_bus(args.bus, receive_ids=CTRL_TO_RIG),
                   realtime=not args.lockstep, duration_s=args.duration,
                   lockstep_timeout_s=args.lockstep_timeout,
                   record_strokes=args.strokes, ready_fd=args.ready_fd,
                   start_fd=args.start_fd,
                   bitrate=args.bitrate, rig=rig)
    summary = node.run()
    summary["bus"] = args.bus
    write_summary(summary, args.summary)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="plant-emulator", description=__doc__.splitlines()[0])
    add_verbosity(ap)
    sub = ap.add_subparsers(dest="cmd")
    o = sub.add_parser("openloop", help="run the rig open loop with fixed decisions")
    o.add_argument("--piston", choices=("pump", "idle", "motor"), default="pump")
    o.add_argument("--rod", choices=("pump", "idle", "motor"), default="motor")
    o.add_argument("--fraction", type=_fraction, default=0.5,
                   help="fraction of the decisions in that mode, evenly spread (0..1)")
    o.add_argument("--duration", type=positive_float, default=0.5, help="model seconds")
    o.add_argument("--hold", metavar="S", type=positive_float, default=None,
                   help="then S seconds with every chamber idle; reports creep_m_s, the "
                        "mean piston speed over the last second of it (or all of a shorter "
                        "hold)")
    o.add_argument("--json", action="store_true", help="print one JSON object")
    o.add_argument("--plot", metavar="FILE.png", type=out_file,
                   help="Figure-4-style plot: the piston bank's chamber 1 through its "
                        "strokes, then the cylinder over the run and the hold (needs "
                        "matplotlib)")
    o.add_argument("--sequence", type=_sequence, default=None, metavar="LIST",
                   help="the strokes --plot traces chamber 1 through, a revolution each "
                        "(e.g. the paper's Fig. 4: pump,idle,motor,motor,pump,pump,motor,"
                        "idle; default: what this run told chamber 1 in its first 8 "
                        "revolutions)")
    _add_config(o)
    o.set_defaults(func=cmd_openloop)
    e = sub.add_parser("beta", help="the oil's effective bulk modulus (table, plot)")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.add_argument("--plot", metavar="FILE.png", type=out_file,
                   help="draw beta(p) (docs/img/beta.png; needs matplotlib: the design "
                        "extra)")
    _add_config(e)
    e.set_defaults(func=cmd_beta)

    b = sub.add_parser("bench", help="plant speed and accuracy against the reference solver")
    b.add_argument("--seconds", type=positive_float, default=3.0,
                   help="model seconds for the rate")
    b.add_argument("--reference-seconds", type=positive_float, default=0.2)
    b.add_argument("--repeats", type=positive_int, default=5, metavar="N",
                   help="runs of --seconds on fresh plants; the rate is their median "
                        "(default 5)")
    b.add_argument("--json", action="store_true")
    _add_config(b)
    b.set_defaults(func=cmd_bench)
    r = sub.add_parser("run", help="play the rig on a CAN bus")
    r.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL", type=bus_spec,
                   help="python-can interface and channel, e.g. socketcan:vcan0")
    mode = r.add_mutually_exclusive_group()
    mode.add_argument("--realtime", action="store_true", default=True,
                      help="pace the shaft by the wall clock at absolute deadlines (default)")
    mode.add_argument("--lockstep", action="store_true",
                      help="advance one sample when its command arrives (or a timeout)")
    r.add_argument("--lockstep-timeout", type=positive_float, default=1.0, metavar="S")
    r.add_argument("--speed-rpm", type=positive_float, default=None)
    r.add_argument("--duration", type=positive_float, default=10.0,
                   help="seconds of shaft time")
    r.add_argument("--summary", metavar="FILE.json", type=out_file)
    r.add_argument("--strokes", action="store_true",
                   help="put the cumulative pump + motor stroke count of every sample in "
                        "the summary (the fault runner checks that nobody pumped)")
    r.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="SCHED_FIFO priority (0: leave the scheduler alone)")
    r.add_argument("--cpu", type=cpu_index, default=None, help="pin to this CPU")
    r.add_argument("--cpu-latency", type=nonneg_int, default=None, metavar="US",
                   help="keep the CPUs out of idle states slower to leave than US "
                        "microseconds while it runs (0: they poll; PM QoS)")
    add_wire_time(r, "play the time of a classic CAN bus at BIT_S bit/s too: this node's "
                     "frames and the controller's through one wire, each for its "
                     "worst-case bit time, arbitration by id (docs/protocol.md, \"Wire "
                     "time\"); not the adapter's bit rate (--bus-option bitrate=N)")
    add_ready_fd(r, start=True)
    _add_config(r)
    add_rig_options(r)
    r.set_defaults(func=cmd_run)
    finish_parser(ap, sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.cmd is None:  # a bare ``plant-emulator``: what there is to run
        ap.print_help()
        return 0
    return dispatch("plant-emulator", args)


if __name__ == "__main__":
    sys.exit(main())
