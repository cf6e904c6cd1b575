"""``ddhcd energy``: the D-DHCD against proportional-valve drives on the same load and the
same motion (docs/energy.md)."""

from __future__ import annotations

import argparse

from ddhcd_rt.config.args import REFERENCE_NAMES, out_dir, positive_float, print_result


def _loads(text: str) -> tuple[str, ...]:
    from ddhcd_rt.ops.energy import LOADS

    names = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [n for n in names if n not in LOADS]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"{text!r}: expected some of {', '.join(LOADS)}")
    return names


def _gains(text: str) -> tuple[float, ...]:
    from ddhcd_rt.cli.robustness import floats

    return tuple(floats(text))


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.ops.energy import KP_GRID, LOADS, energy_case, without_traces, write_report

    res = energy_case(args.config, args.reference, args.duration, args.loads or tuple(LOADS),
                      args.kp or KP_GRID, progress=not args.json)
    if args.out:
        res["files"] = [str(f) for f in write_report(res, out_dir(args.out))]
    slim = without_traces(res)
    if args.json:
        print_result(slim, True)
        return 0
    from ddhcd_rt.ops.energy import summary_md

    print(summary_md(res))
    if args.out:
        print("files: " + ", ".join(res["files"]))
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("energy", help="the D-DHCD against proportional-valve drives "
                       "(constant pressure, load sensing): energy by kind, tracking, saving")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--reference", metavar="NAME|FILE.csv", default=None,
                   help=f"the motion: {', '.join(REFERENCE_NAMES)} or a CSV "
                        "t_s,position_m (default: reference.name); played slower where the "
                        "D-DHCD's banks cannot give what it asks, for every drive alike")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="model seconds (default: two periods of a periodic reference as "
                        "played, else 10); the energies are those of the last full period "
                        "when the run holds two, else of the whole run")
    p.add_argument("--loads", type=_loads, default=None, metavar="NAME,...",
                   help="operating points (default nominal,heavy,light: 0, +10, -2 kN "
                        "against extension)")
    p.add_argument("--kp", type=_gains, default=None, metavar="K,...",
                   help="the valve drives' position gains to tune over, 1/s (default "
                        "5,10,20,40,80)")
    p.add_argument("--out", metavar="DIR", help="energy.json, summary.md and the figures")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
