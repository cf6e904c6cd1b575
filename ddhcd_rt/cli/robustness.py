"""``ddhcd robustness`` and ``ddhcd sweep``: the servo law against plants that are not its
design model, and grids of designs x plants, on local processes or a dask cluster."""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ddhcd_rt.config.args import out_dir, positive_float, positive_int, print_result
from ddhcd_rt.core.errors import ClusterError, UsageError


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


def security(scheduler: str, ca: str | None, cert: str | None, key: str | None) -> Any:
    """dask's ``Security`` for a ``tls://`` scheduler (the cluster's CA, this client's
    certificate and key; encryption required), None for a plain ``tcp://`` one. A
    ``tls://`` address without the three files, or the files without one, is refused."""
    files = {"--tls-ca": ca, "--tls-cert": cert, "--tls-key": key}
    if not scheduler.startswith("tls://"):
        if any(files.values()):
            raise UsageError("--tls-ca/--tls-cert/--tls-key: the scheduler's address must "
                             f"be tls://, not {scheduler!r}")
        return None
    missing = [k for k, v in files.items() if not v]
    if missing:
        raise UsageError(f"--scheduler {scheduler}: a TLS cluster needs {', '.join(missing)} "
                         "(its CA, this client's certificate and key)")
    for k, v in files.items():
        if not Path(str(v)).is_file():
            raise UsageError(f"{k} {v}: no such file")
    from distributed.security import Security

    return Security(tls_ca_file=ca, tls_client_cert=cert, tls_client_key=key,
                    require_encryption=True)


@contextlib.contextmanager
def executor(scheduler: str | None, tls_ca: str | None = None, tls_cert: str | None = None,
             tls_key: str | None = None) -> Iterator[cf.Executor | None]:
    """A dask.distributed cluster's executor at ``scheduler`` (tcp://host:port, or tls://
    with the three files), or None. A cluster runs its workers' code, and their results
    are unpickled here: connect only to your own (docs/operations.md)."""
    if not scheduler:
        if any((tls_ca, tls_cert, tls_key)):
            raise UsageError("--tls-ca/--tls-cert/--tls-key go with --scheduler tls://...")
        yield None
        return
    sec = security(scheduler, tls_ca, tls_cert, tls_key)
    from distributed import Client

    try:
        client = Client(scheduler, timeout=30, security=sec)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"cannot reach the scheduler {scheduler}: {type(exc).__name__}: "
                           f"{exc}") from None
    try:
        yield client.get_executor()
    finally:
        client.close()


def run_robustness(args: argparse.Namespace) -> int:
    from ddhcd_rt.ops.robustness import robustness, table_md

    with executor(args.scheduler, args.tls_ca, args.tls_cert, args.tls_key) as ex:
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

    with executor(args.scheduler, args.tls_ca, args.tls_cert, args.tls_key) as ex:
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
                   help="a dask.distributed scheduler (tcp://host:port, or tls://host:port "
                        "with the three --tls- files) to run the points on: your own "
                        "cluster only, it runs its workers' code (pip install '.[sweep]')")
    p.add_argument("--tls-ca", metavar="FILE", help="the TLS cluster's CA certificate")
    p.add_argument("--tls-cert", metavar="FILE", help="this client's TLS certificate")
    p.add_argument("--tls-key", metavar="FILE", help="this client's TLS private key")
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
