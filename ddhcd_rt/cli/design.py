"""``ddhcd design``: LQR + Kalman design from the parameters, written as a gain file."""

from __future__ import annotations

import argparse

from ddhcd_rt.config.args import out_file, print_result


def run(args: argparse.Namespace) -> int:
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.control.gains import dump
    from ddhcd_rt.design.lqr import design

    params = load_params(args.config)
    acc = None if args.accumulators is None else args.accumulators == "yes"
    doc = design(params, args.model, args.timing, acc, args.tracking,
                 coulomb=not args.no_coulomb)
    dump(doc, args.output)
    summary = {"output": args.output, "id": doc["id"], "states": doc["model"]["states"],
               "model": args.model, "timing": doc["model"]["timing"],
               "accumulators": doc["model"]["accumulators"], "tracking": doc["tracking"],
               "spectral_radius": doc["spectral_radius"],
               "observer_spectral_radius": doc["observer_spectral_radius"],
               "stable": doc["spectral_radius"] < 1.0, "fingerprint": doc["fingerprint"],
               "design_time_s": doc["design_time_s"]}
    print_result(summary, args.json)
    return 0


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("design", help="design the controller and write a gain file")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--model", choices=("full", "reduced"), default="full",
                   help="with the DDM and modulator dynamics (Eq. 28) or without (Eq. 29)")
    p.add_argument("--timing", choices=("rig", "paper"), default=None,
                   help="FIR timing (default: control.fir_timing)")
    p.add_argument("--accumulators", choices=("yes", "no"), default=None,
                   help="accumulators in the design model (default: control.model_accumulators)")
    p.add_argument("--tracking", choices=("paper", "servo"), default=None,
                   help="paper: u = -K x_s (the paper's law); servo: the same K on the error "
                        "to the reference's state trajectory plus the model-inverse "
                        "feedforward (docs/control.md; default: control.tracking)")
    p.add_argument("--no-coulomb", action="store_true",
                   help="servo: leave the Coulomb friction out of the feedforward")
    p.add_argument("-o", "--out", "--output", dest="output", metavar="GAINS.json",
                   required=True, type=out_file, help="the gain file to write")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
