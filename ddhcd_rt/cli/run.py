"""``ddhcd run``: the controller process on a CAN bus (also what the systemd unit runs)."""

from __future__ import annotations

import argparse
import logging

from ddhcd_rt.config.args import (
    LAWS,
    add_ready_fd,
    bus_spec,
    cpu_index,
    log_file,
    nonneg_int,
    out_file,
    positive_float,
    write_summary,
)
from ddhcd_rt.core.errors import ConfigError
from ddhcd_rt.core.paths import DEFAULT_KEY

log = logging.getLogger(__name__)


def _pick(cli, settings: dict, key: str, default=None):
    return cli if cli is not None else settings.get(key, default)


def run(args: argparse.Namespace) -> int:
    """The controller with its arguments resolved: each one from the command line, else
    from controller.toml (``--etc``), else its default (``runtime.service``)."""
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.core.rt import current_scheduling, realtime_setup
    from ddhcd_rt.runtime.service import (
        RunOptions,
        controller_node,
        make_controller,
        startup_gains,
    )
    from ddhcd_rt.runtime.systemd import key_path, notifier, read_settings, state_dir

    settings = read_settings(args.etc)
    bus_spec = _pick(args.bus, settings, "bus")
    if not bus_spec:
        raise ConfigError("no bus: give --bus INTERFACE:CHANNEL or bus = ... in "
                          "controller.toml")
    params = load_params(_pick(args.config, settings, "config"))
    gains, source, store = startup_gains(params, state_dir(args.state_dir, settings),
                                         _pick(args.gains, settings, "gains"))
    law = _pick(args.law, settings, "law", "auto")
    ctl = make_controller(params, gains, _pick(args.reference, settings, "reference"),
                          args.shape, law=law)
    log.info("law: %s", ctl.law_why)
    notify, wd_interval = notifier()
    prio, cpu = _pick(args.rt_priority, settings, "rt_priority", 0), _pick(args.cpu, settings,
                                                                          "cpu")
    lat = _pick(args.cpu_latency, settings, "cpu_latency_us")
    log.info("real-time: %s", realtime_setup(prio or None, cpu, cpu_latency_us=lat)
             if prio or cpu is not None or lat is not None else current_scheduling())
    opts = RunOptions(duration_s=args.duration, end_after_silence_s=args.end_after_silence,
                      sample_timeout_s=args.sample_timeout, lockstep=args.lockstep,
                      timing_floor=args.timing_floor, record=args.record,
                      ready_fd=args.ready_fd,
                      health=("off" if args.no_health else
                              "detect" if args.no_isolation else "isolate"))
    node = controller_node(params, ctl, bus_spec, source=source, store=store,
                           key_file=key_path(args.key, settings), opts=opts, notify=notify,
                           watchdog_interval_s=wd_interval)
    log.info("gains %s (%s), bus %s", gains.id, source, bus_spec)
    summary = node.run()
    summary.bus = bus_spec
    write_summary(summary.to_dict(), args.summary)
    return 0 if summary.state != "FAULT" else 1


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the controller on a CAN bus")
    p.add_argument("--bus", metavar="INTERFACE:CHANNEL", type=bus_spec,
                   help="python-can interface and channel, e.g. socketcan:vcan0")
    p.add_argument("--gains", metavar="GAINS.json",
                   help="gain file (used when the state directory has no active set)")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--reference", metavar="NAME|FILE.csv", default=None)
    p.add_argument("--shape", action="store_true",
                   help="play a reference that asks more flow than the banks deliver slower "
                        "until it fits (default: refused at start, naming the limit)")
    p.add_argument("--etc", metavar="DIR", help="read DIR/controller.toml (the service: "
                   "/etc/ddhcd, or $CONFIGURATION_DIRECTORY)")
    p.add_argument("--state-dir", metavar="DIR", help="persist uploaded gain sets here "
                   "(the service: /var/lib/ddhcd, or $STATE_DIRECTORY)")
    p.add_argument("--key", metavar="FILE|none",
                   help="gain-upload key (root-only file; default: "
                        "$CREDENTIALS_DIRECTORY/gain-key, else key in controller.toml, else "
                        f"{DEFAULT_KEY} when it exists, the file ddhcd gains upload signs "
                        "with); none, or no file: uploads are refused")
    p.add_argument("--record", metavar="LOG", type=log_file,
                   help="python-can log of the bus (.asc/.blf/.log)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="stop after S wall seconds")
    p.add_argument("--end-after-silence", type=positive_float, default=None, metavar="S",
                   help="stop when no frame came for S seconds after the stream began")
    p.add_argument("--summary", metavar="FILE.json", type=out_file,
                   help="write the summary here")
    p.add_argument("--sample-timeout", type=positive_float, default=None, metavar="S",
                   help="HOLD when no complete sample came for S seconds (default: "
                        "hil.sample_timeout_samples periods, the reach of the plans; 2 s "
                        "with --lockstep)")
    p.add_argument("--lockstep", action="store_true",
                   help="the rig runs in lock-step (plant-emulator --lockstep: it waits for "
                        "each command): no deadlines, so no sample is ever too old to "
                        "decide on")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority of the loop (0: leave the scheduler alone)")
    p.add_argument("--cpu", type=cpu_index, default=None, help="pin the loop to this CPU")
    p.add_argument("--cpu-latency", type=nonneg_int, default=None, metavar="US",
                   help="keep the CPUs out of idle states slower to leave than US "
                        "microseconds while the loop runs (0: they poll; PM QoS, "
                        "/dev/cpu_dma_latency; docs/operations.md)")
    p.add_argument("--no-isolation", action="store_true",
                   help="the chamber health monitor detects and reports failed chambers "
                        "but keeps asking them to stroke (for comparison)")
    p.add_argument("--no-health", action="store_true",
                   help="no chamber health monitor at all (the loop's time without it)")
    p.add_argument("--law", choices=LAWS, default=None,
                   help="the control law: compiled (built by pip at install), python (the "
                        "reference), or auto (default: compiled where it was built); the "
                        "log and the summary say which ran")
    p.add_argument("--timing-floor", action="store_true",
                   help="a diagnostic: leave the control law out and command every sample "
                        "idle (the load holds); the controller's time and the command "
                        "latency are then the rest of the path's, the bus's and the "
                        "platform's (ddhcd loopback --timing-floor)")
    add_ready_fd(p)
    p.set_defaults(func=run)
