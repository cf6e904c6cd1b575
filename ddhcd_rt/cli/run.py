"""``ddhcd run``: the controller process on a CAN bus (also what the systemd unit runs)."""

from __future__ import annotations

import argparse
import logging

from ddhcd_rt.config.args import (
    add_ready_fd,
    bus_spec,
    cpu_index,
    log_file,
    nonneg_int,
    out_file,
    positive_float,
    write_summary,
)
from ddhcd_rt.config.params import ConfigError, load_params
from ddhcd_rt.control.gains import GainError, read_bytes

log = logging.getLogger(__name__)

LOCKSTEP_TIMEOUT_S = 2.0  # s: a lock-step rig integrates between samples, at its own pace


def _pick(cli, settings: dict, key: str, default=None):
    return cli if cli is not None else settings.get(key, default)


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.control.law import Controller
    from ddhcd_rt.control.references import position_reference
    from ddhcd_rt.runtime.node import ControllerNode
    from ddhcd_rt.runtime.systemd import key_path, notifier, read_settings, state_dir
    from ddhcd_rt.wire.bus import open_bus
    from ddhcd_rt.wire.protocol import CTRL_RECEIVES

    settings = read_settings(args.etc)
    bus_spec = _pick(args.bus, settings, "bus")
    if not bus_spec:
        raise ConfigError("no bus: give --bus INTERFACE:CHANNEL or bus = ... in "
                          "controller.toml")
    params = load_params(_pick(args.config, settings, "config"))
    ts = params.ddm.sample_period_s
    from ddhcd_rt.runtime.gain_server import gain_service, loop_receive_ids, make_check
    from ddhcd_rt.runtime.swap import GainSwaps

    # the gain set: the persisted active one (a restart comes back with the last upload),
    # else the previous one, else the configured file; each passes the full check
    check_any = make_check(params)
    sdir = state_dir(args.state_dir, settings)
    store = None
    gains, source = None, ""
    if sdir:
        from ddhcd_rt.runtime.gain_store import GainStore

        store = GainStore(sdir)
        gains = store.load_active(check_any)
        source = "persisted"
    gains_file = _pick(args.gains, settings, "gains")
    if gains is None:
        if not gains_file:
            raise GainError("no gain set: give --gains FILE (the state directory has none)")
        try:
            gains = check_any(read_bytes(gains_file))
        except GainError as exc:
            raise GainError(f"{gains_file}: {exc}") from None
        source = f"file:{gains_file}"
    check = make_check(params, gains)  # uploads: the running set's structure
    from ddhcd_rt.control.feedforward import fit_reference

    ref, fit = fit_reference(params, position_reference(params, _pick(args.reference, settings,
                                                                      "reference")),
                             args.shape)
    if fit["time_scale"] != 1.0:
        log.warning("reference shaped: played %.3f times as fast (it asked %.2f of a bank's "
                    "flow)", fit["time_scale"], max(fit["demand"]["piston"],
                                                    fit["demand"]["rod"]))
    ctl = Controller(gains, params.ddm.chambers_per_bank, ref,
                     params.control.rod_pressure_reference_pa, ts)
    notify, wd_interval = notifier()
    prio, cpu = _pick(args.rt_priority, settings, "rt_priority", 0), _pick(args.cpu, settings,
                                                                          "cpu")
    from ddhcd_rt.core.rt import current_scheduling, realtime_setup

    lat = _pick(args.cpu_latency, settings, "cpu_latency_us")
    log.info("real-time: %s", realtime_setup(prio or None, cpu, cpu_latency_us=lat)
             if prio or cpu is not None or lat is not None else current_scheduling())
    # the bus opens after the warm-up: no frames queue up (to be rejected as stale) while
    # the law and the codec warm
    receive_ids = loop_receive_ids(bus_spec, CTRL_RECEIVES)
    swaps = GainSwaps()
    service = gain_service(check, store, key_path(args.key, settings), source, bus_spec,
                           swaps, active=lambda: ctl.g)
    node = ControllerNode(ctl, lambda: open_bus(bus_spec, receive_ids=receive_ids),
                          hil=params.hil, sample_period_s=ts,
                          duration_s=args.duration, end_after_silence_s=args.end_after_silence,
                          timeout_samples=(args.sample_timeout / ts if args.sample_timeout
                                           else LOCKSTEP_TIMEOUT_S / ts if args.lockstep
                                           else None),
                          realtime=not args.lockstep, timing_floor=args.timing_floor,
                          record=args.record, notify=notify,
                          watchdog_interval_s=wd_interval, ready_fd=args.ready_fd,
                          gain_service=service, swaps=swaps)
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
    p.add_argument("--key", metavar="FILE", help="gain-upload key (root-only file; default: "
                   "$CREDENTIALS_DIRECTORY/gain-key); without one, uploads are refused")
    p.add_argument("--record", metavar="LOG", type=log_file,
                   help="python-can log of the bus (.asc/.blf/.log)")
    p.add_argument("--duration", type=positive_float, default=None, help="stop after S seconds")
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
    p.add_argument("--timing-floor", action="store_true",
                   help="a diagnostic: leave the control law out and command every sample "
                        "idle (the load holds); the controller's time and the command "
                        "latency are then the rest of the path's, the bus's and the "
                        "platform's (ddhcd loopback --timing-floor)")
    add_ready_fd(p)
    p.set_defaults(func=run)
