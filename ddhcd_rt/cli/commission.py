"""``ddhcd commission``: guarded experiments against the rig on a bus, recorded (docs/
operations.md, "Bringing up a real rig")."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ddhcd_rt.config.args import bus_spec, cpu_index, nonneg_int, positive_float, print_result


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.core.errors import UsageError
    from ddhcd_rt.ops.commission import experiment
    from ddhcd_rt.ops.commission.law import Limits
    from ddhcd_rt.ops.commission.run import commission, parse_steps

    params = load_params(args.config)
    experiment.REALTIME[:] = [args.rt_priority, args.cpu]
    experiment.START_TIMEOUT_S = args.start_timeout
    steps = parse_steps(args.steps)
    limits = Limits.load(args.limits, params) if args.limits else Limits.default(params)

    def confirm(step: str) -> bool:
        if args.yes:
            return True
        if not sys.stdin.isatty():
            raise UsageError(f"step {step} moves the cylinder: confirm with --yes (no "
                             "terminal to ask on)")
        return input(f"ddhcd commission: run step {step} (it moves the cylinder)? "
                     "[y/N] ").strip().lower() in ("y", "yes")

    report = commission(params, args.bus, Path(args.out), limits, steps, confirm,
                        step_seconds=args.step_seconds, gains=args.gains,
                        verify_seconds=args.verify_seconds, retries=args.retries,
                        excite_seconds=args.excite_seconds)
    if args.json:
        print_result(report, True)
    else:
        for name, res in report["steps"].items():
            if name == "listen":
                print(f"listen   rig at {res['shaft_rpm']} rpm, sample period "
                      f"{res['sample_period_ms']} ms, {sum(res['frames'].values())} frames, "
                      f"none rejected" if not res["rejected"] else f"rejected {res['rejected']}")
            elif name == "conformance":
                bad = res["failed"]
                print(f"conformance  {len(res['checks'])} checks passed" if not bad
                      else f"conformance  failed: {'; '.join(bad)}")
            elif name == "sensors":
                pn, sa = res["pressure_noise_bar"], res.get("side_minus_accumulator_bar", {})
                print(f"sensors  pressure noise piston {pn['piston']} bar, rod {pn['rod']} bar; "
                      f"position noise {res['position_noise_um']} um, steps of "
                      f"{res['position_resolution_um']} um; side - accumulator "
                      f"{sa.get('piston')} / {sa.get('rod')} bar")
            elif name == "excite":
                pts = ", ".join(f"{p['position_mm']:g} mm: moved {p.get('position_spread_mm')}"
                                f" mm, piston {p.get('pressure_spread_bar', {}).get('piston')}"
                                " bar" for p in res["points"])
                print(f"excite   multisine {res['frequencies_hz']} Hz at {pts} (spread); "
                      f"RMS {res.get('rms_position_error_mm')} mm, holds {res.get('holds')}")
            elif name == "verify":
                fr = res.get("chamber_fractions", {}).get("piston", [])
                print(f"verify   gains {res['gains_id']}: RMS {res.get('rms_position_error_mm')} "
                      f"mm, max {res.get('max_position_error_mm')} mm, holds "
                      f"{res.get('holds')}; piston chambers {min(fr, default=0):.2f}.."
                      f"{max(fr, default=0):.2f} of V_d; declared failed "
                      f"{[(e['bank'], e['index']) for e in res['chambers_failed']]}; "
                      f"outliers {[(o['bank'], o['index']) for o in res.get('outliers', [])]}")
        print(f"commission: {'ok' if report['ok'] else report.get('stopped')}; "
              f"everything in {args.out}/commission.json")
    return 0 if report["ok"] else 1


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("commission", help="guarded experiments against a rig on the bus, "
                                          "recorded (listen, conformance, sensors, excite, verify)")
    p.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL", type=bus_spec)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="an empty directory for the recordings (.blf) and summaries (.json)")
    p.add_argument("--limits", metavar="FILE", default=None,
                   help="a TOML file with [limits] (position_min_m, position_max_m, "
                        "velocity_max_m_s, pressure_max_pa, pressure_min_pa; default: 10 %% "
                        "of the stroke from each end, 0.1 m/s, the relief less 20 bar)")
    p.add_argument("--steps", default="all", metavar="LIST",
                   help="which steps, comma-separated: listen, conformance, sensors, "
                        "excite, verify (default all)")
    p.add_argument("--step-seconds", type=positive_float, default=2.0, metavar="S",
                   help="how long listen and sensors record (wall s, default 2)")
    p.add_argument("--gains", metavar="GAINS.json", default=None,
                   help="the gains verify runs (default: the shipped set)")
    p.add_argument("--excite-seconds", type=positive_float, default=6.0, metavar="S",
                   help="how long excite plays its multisine at each of its three operating "
                        "points (wall s, default 6; more than 1: its fade in and out)")
    p.add_argument("--verify-seconds", type=positive_float, default=12.0, metavar="S",
                   help="how long verify runs the closed loop (wall s, default 12)")
    p.add_argument("--retries", type=nonneg_int, default=2, metavar="N",
                   help="how often an experiment the controller's own hold voided (a late "
                        "or bad frame; not a limit) is played again (default 2; each "
                        "voided recording is kept as NAME.held-N.blf)")
    p.add_argument("--start-timeout", type=positive_float, default=10.0, metavar="S",
                   help="how long an experiment waits for the rig's first sample before it "
                        "says no rig answered (wall s, default 10)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority of the experiments' loop (as ddhcd run; "
                        "default: the default scheduling)")
    p.add_argument("--cpu", type=cpu_index, default=None,
                   help="pin the experiments' loop to this CPU")
    p.add_argument("--yes", action="store_true",
                   help="do not ask before a step that moves the cylinder")
    p.add_argument("--json", action="store_true")
    p.add_argument("--config", metavar="FILE",
                   help="the config the rig is checked against (default: the built-in one)")
    p.set_defaults(func=run)
