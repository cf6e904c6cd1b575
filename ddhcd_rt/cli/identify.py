"""``ddhcd identify``: fit the plant model to a commissioning's recordings and write the
rig's config (docs/operations.md, "Bringing up a real rig")."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ddhcd_rt.config.args import new_file, out_file, positive_int, print_result


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.ops.identify.run import identify

    params = load_params(args.config)
    specimen = None
    if args.check is not None:
        from plant_emulator.specimen import Specimen

        specimen = Specimen.choose(args.check, params)
    bar = None
    if not args.json and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=args.max_iterations, desc="identify", unit="iteration",
                   leave=False)

    def progress(i: int, cost: float) -> None:
        if bar is not None:
            bar.set_postfix(cost=f"{cost:.4g}")
            bar.update(1)

    try:
        summary = identify(Path(args.directory), params,
                           Path(args.out) if args.out else None, workers=args.workers,
                           max_iterations=args.max_iterations, plot=args.plot,
                           specimen=specimen, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print_result(summary, True)
        return 0
    print(f"identify: fitted on {summary['fitted_on']['experiment']} "
          f"({summary['fitted_on']['seconds']} s) in {summary['fit']['seconds']} s, "
          f"{summary['fit']['replays']} replays")
    for r in summary["parameters"]:
        flag = "" if r["determined"] else "  NOT determined: " + r.get(
            "note", r.get("would_determine", ""))
        print(f"  {r['name']:50s} {r['value']:12.5g} +- {r['ci95']:9.3g}{flag}")
    for b in summary["effective_bulk_modulus"]:
        print(f"  effective bulk modulus, {b['side']} side at {b['pressure_bar']} bar: "
              f"{b['value_pa'] / 1e5:.0f} bar")
    v = summary["validation"]
    m = v["misfit"]
    print(f"validation on {v['experiment']} ({v['ahead_s']:g} s ahead): pressures "
          f"{m['pressure_piston_bar']} / {m['pressure_rod_bar']} bar, position "
          f"{m['position_mm']} mm RMS ({'within' if v['ok'] else 'NOT within'} "
          f"{v['targets']['pressure_rms_bar']} bar, {v['targets']['position_rms_mm']} mm)")
    if "output" in summary:
        print(f"wrote {summary['output']}: ddhcd design --config {summary['output']} "
              "-o G.json")
    if "check" in summary:
        c = summary["check"]
        print(f"check against {c['specimen']}: parameters "
              f"{'within' if c['parameters_ok'] else 'NOT within'} their tolerances; RMS "
              f"mm {c['rms_position_error_mm']} (fitted / true {c['rms_ratio_fitted_to_true']})"
              f": {'ok' if c['ok'] else 'missed'}")
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("identify", help="fit the plant model to a commissioning's "
                                        "recordings and write the rig's config")
    p.add_argument("directory", metavar="DIR",
                   help="a ddhcd commission --out directory with its excite step "
                        "(and verify, validated on)")
    p.add_argument("--out", metavar="RIG.toml", type=new_file, default=None,
                   help="write the fitted config here (never over an existing file)")
    p.add_argument("--plot", metavar="FILE", type=out_file, default=None,
                   help="measured against predicted on the held-out experiment (needs "
                        "the design extra: matplotlib)")
    p.add_argument("--check", metavar="SPECIMEN", default=None,
                   help="a specimen's seed or file (plant-emulator --specimen): compare "
                        "the fit with its true parameters and track it offline with the "
                        "fitted, the true and the shipped gains")
    p.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1),
                   metavar="N", help="replays in parallel (threads; default: 2 or the CPUs)")
    p.add_argument("--max-iterations", type=positive_int, default=20, metavar="N",
                   help="the solver's function evaluations at most (default 20; each "
                        "iteration replays the experiment once per parameter)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--config", metavar="FILE",
                   help="the config the commissioning ran with (default: the built-in one)")
    p.set_defaults(func=run)
