"""``ddhcd robustness`` and ``ddhcd sweep``: the servo law against plants that are not its
design model, and grids of designs x plants, on local processes or a dask cluster."""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
from collections.abc import Iterator

from ddhcd_rt.config.args import out_dir, positive_float, positive_int, print_result


def floats(text: str) -> list[float]:
    """A comma-separated list of numbers > 0 (a sweep axis)."""
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected numbers separated by commas"
                                         ) from None
    if not vals or not all(v > 0 and v < float("inf") for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: expected finite numbers > 0")
    return vals


@contextlib.contextmanager
def executor(scheduler: str | None) -> Iterator[cf.Executor | None]:
    """A dask.distributed cluster's executor at ``scheduler`` (host:port), or None."""
    if not scheduler:
        yield None
        return
    from distributed import Client

    client = Client(scheduler, timeout=30)
    try:
        yield client.get_executor()
    finally:
        client.close()


def run_robustness(args: argparse.Namespace) -> int:
    from ddhcd_rt.ops.robustness import robustness, table_md

    with executor(args.scheduler) as ex:
        res = robustness(args.config, args.duration, args.reference, args.tracking,
                         workers=args.workers, executor=ex, progress=not args.json)
    if args.json:
        print_result(res, True)
    else:
        print(table_md(res))
        print(f"all stable: {res['all_stable']}, worst RMS "
              f"{res['worst_rms_position_error_m'] * 1e3:.2f} mm ({res['target']}: "
              f"{'met' if res['ok'] else 'missed'})")
    return 0


def run_sweep(args: argparse.Namespace) -> int:
    from ddhcd_rt.ops.robustness import sweep, write_sweep

    with executor(args.scheduler) as ex:
        res = sweep(args.config, args.q, args.r, args.volume_l, args.precharge, args.duration,
                    args.reference, args.tracking, workers=args.workers, executor=ex,
                    progress=not args.json)
    files = write_sweep(res, out_dir(args.out))
    res["files"] = [str(f) for f in files]
    print_result(res if args.json else {k: res[k] for k in ("points", "stable", "refused",
                                                             "best", "files")}, args.json)
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--duration", type=positive_float, default=10.0,
                   help="model seconds per run (default 10)")
    p.add_argument("--reference", default=None)
    p.add_argument("--tracking", choices=("paper", "servo"), default=None,
                   help="the law to test (default: control.tracking)")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="local processes (default 1: in this one)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="a dask.distributed scheduler (host:port) to run the points on "
                        "(pip install '.[sweep]')")
    p.add_argument("--json", action="store_true")


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robustness", help="the gains against plants that differ from their "
                       "design model (mass, oil, friction, pre-charge, speed)")
    _common(p)
    p.set_defaults(func=run_robustness)
    s = sub.add_parser("sweep", help="a grid of designs x plants (Q/R weights, accumulator "
                       "volume and pre-charge): table and trade-off plot")
    _common(s)
    s.add_argument("--q", type=floats, default=[1.0, 5.0, 50.0], metavar="Q,...",
                   help="q_integral_position values (default 1,5,50)")
    s.add_argument("--r", type=floats, default=[1.0], metavar="R,...",
                   help="R weights, both banks (default 1)")
    s.add_argument("--volume-l", type=floats, default=[1.5, 3.0, 6.0], metavar="L,...",
                   help="accumulator volumes, both sides, litres (default 1.5,3,6)")
    s.add_argument("--precharge", type=floats, default=[0.8, 1.0, 1.2], metavar="F,...",
                   help="pre-charge factors on the configured ones (default 0.8,1,1.2)")
    s.add_argument("--out", metavar="DIR", default="out/sweep")
    s.set_defaults(func=run_sweep)
