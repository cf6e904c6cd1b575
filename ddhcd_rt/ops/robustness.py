"""Robustness and design sweeps: the servo law against plants that are not its design
model, and grids of designs x plants, run in parallel.

``robustness``: the gains designed for the nominal parameters drive plants whose load
mass, oil stiffness, friction and accumulator pre-charge differ (the controller knows
nothing of it); a shaft speed other than the nominal changes the sample period, so that
row gets a design of its own. One row per case: stable, RMS and max position error, max
rod-pressure error.

``sweep``: every combination of LQR weights (designs) and accumulator volume/pre-charge
(plants, the paper says its accumulators were not optimised), each designed for its
plant, with the tracking and the energy of each point.

Both run their points on an executor: local processes (``workers``) or any
``concurrent.futures.Executor``; a dask.distributed cluster gives one with
``Client(address).get_executor()`` (the ``sweep`` extra; ``ddhcd sweep --scheduler``).
"""

from __future__ import annotations

import concurrent.futures as cf
import itertools
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.core.errors import ClusterError

# (name, the plant's overrides) — the design stays the nominal one
CASES: tuple[tuple[str, dict[str, dict[str, Any]]], ...] = (
    ("nominal", {}),
    ("load mass -50 %", {"cylinder": {"mass_kg": 0.5}}),
    ("load mass +50 %", {"cylinder": {"mass_kg": 1.5}}),
    ("oil softer: beta_max -50 %, air +50 %", {"cylinder": {"bulk_modulus_max_pa": 0.5},
                                                "oil": {"air_fraction": 1.5}}),
    ("oil stiffer: beta_max +50 %, air -50 %", {"cylinder": {"bulk_modulus_max_pa": 1.5},
                                                 "oil": {"air_fraction": 0.5}}),
    ("friction -50 %", {"cylinder": {"viscous_friction_ns_per_m": 0.5,
                                     "coulomb_friction_n": 0.5, "stribeck_friction_n": 0.5}}),
    ("friction +50 %", {"cylinder": {"viscous_friction_ns_per_m": 1.5,
                                     "coulomb_friction_n": 1.5, "stribeck_friction_n": 1.5}}),
    ("accumulator pre-charge -20 %", {"accumulator": {"precharge_piston_pa": 0.8,
                                                      "precharge_rod_pa": 0.8}}),
    ("accumulator pre-charge +20 %", {"accumulator": {"precharge_piston_pa": 1.2,
                                                      "precharge_rod_pa": 1.2}}),
    ("shaft 1200 rpm (its own design)", {"ddm": {"speed_rpm": 1200 / 1500}}),
    ("shaft 1800 rpm (its own design)", {"ddm": {"speed_rpm": 1800 / 1500}}),
)

#: a run counts as stable when its error stays under this after the first second (m) and
#: its fractions are not pinned to their limits
STABLE_MAX_ERROR_M = 0.01
STABLE_MAX_SATURATED = 0.5


def scaled(params: Any, factors: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Overrides that multiply the named parameters of ``params`` by their factors."""
    return {sec: {k: getattr(getattr(params, sec), k) * f for k, f in vals.items()}
            for sec, vals in factors.items()}


def _merge(a: dict[str, dict[str, Any]], b: dict[str, dict[str, Any]]
           ) -> dict[str, dict[str, Any]]:
    out = {s: dict(v) for s, v in a.items()}
    for s, v in b.items():
        out.setdefault(s, {}).update(v)
    return out


#: the fields of a point its row does not carry (the overrides it ran with)
NOT_ECHOED = ("design", "plant")


def run_point(point: dict[str, Any]) -> dict[str, Any]:
    """One closed-loop run (a process of its own may run it: plain data in and out).

    ``point``: ``config`` (a TOML path or None), ``design`` (overrides the design is made
    for), ``plant`` (overrides of the plant that runs), ``tracking``, ``reference``,
    ``duration_s``, and anything else, passed through to the row.
    """
    import os

    from ddhcd_rt.config.params import ConfigError, load_params
    from ddhcd_rt.control.gains import validate
    from ddhcd_rt.core.errors import DesignError
    from ddhcd_rt.design.lqr import design
    from ddhcd_rt.ops.simulate import simulate

    row = {k: v for k, v in point.items() if k not in NOT_ECHOED}
    row["worker_pid"] = os.getpid()
    dp = load_params(point.get("config"), point.get("design") or None)
    pp = load_params(point.get("config"), _merge(point.get("design") or {},
                                                 point.get("plant") or {}) or None)
    try:
        g = validate(design(dp, tracking=point.get("tracking")), dp.fingerprint(),
                     dp.ddm.sample_period_s)
    except DesignError as exc:
        return dict(row, stable=False, error=str(exc))
    try:
        res = simulate(pp, g, point.get("reference"), point.get("duration_s", 10.0),
                       shape=bool(point.get("shape")), controller_params=dp)
    except ConfigError as exc:   # this plant cannot give what the reference asks
        return dict(row, stable=False, refused=str(exc))
    m = res.metrics
    t = res.col("t_s")
    e = res.col("position_m") - res.col("reference_m")
    after = np.abs(e[t >= 1.0]) if (t >= 1.0).any() else np.abs(e)
    finite = bool(np.all(np.isfinite(e)))
    stable = (finite and float(after.max()) < STABLE_MAX_ERROR_M
              and m["saturated_fraction"] < STABLE_MAX_SATURATED)
    return dict(row, stable=stable,
                rms_position_error_m=m["rms_position_error_m"],
                max_position_error_m=m["max_position_error_m"],
                max_pressure_error_bar=m["max_pressure_error_bar"],
                saturated_fraction=m["saturated_fraction"],
                shaft_energy_j=m["shaft_energy_j"], valve_loss_j=m["valve_loss_j"],
                reference_time_scale=m["reference_time_scale"],
                spectral_radius=g.spectral_radius)


def _plain(v: Any) -> bool:
    """JSON-like data: what a row may hold."""
    if v is None or isinstance(v, bool | int | float | str):
        return True
    if isinstance(v, list | tuple):
        return all(_plain(x) for x in v)
    if isinstance(v, dict):
        return all(isinstance(k, str) and _plain(x) for k, x in v.items())
    return False


def check_row(point: dict[str, Any], row: Any) -> dict[str, Any]:
    """``row`` as a result of ``point``, or ClusterError: a dict of plain data, with
    ``stable`` a bool, echoing the point's own fields. A cluster's worker runs what its
    owner put there, and a result is unpickled here before anything can look at it: this
    check keeps a wrong answer from being taken (and from a traceback later), it does not
    make a stranger's cluster safe (docs/control.md, "A cluster is trusted, by design")."""
    def refuse(why: str) -> ClusterError:
        return ClusterError(f"a worker returned {why}, not the result of its point: the run "
                            "is refused (a cluster runs its workers' code: use only your own)")

    if not isinstance(row, dict):
        raise refuse(f"a {type(row).__name__}")
    if not _plain(row):
        bad = next(k for k, v in row.items() if not isinstance(k, str) or not _plain(v))
        raise refuse(f"a row whose {bad!r} is not plain data")
    if not isinstance(row.get("stable"), bool):
        raise refuse("a row without a 'stable' flag")
    for k, v in point.items():
        if k not in NOT_ECHOED and row.get(k) != v:
            raise refuse(f"a row for another point ({k}: {row.get(k)!r}, asked {v!r})")
    return row


def run_points(points: list[dict[str, Any]], workers: int = 1,
               executor: cf.Executor | None = None, progress: bool = False
               ) -> list[dict[str, Any]]:
    """Every point through ``run_point``: in this process (workers <= 1), on local
    processes, or on ``executor``; the rows in the points' order."""
    from ddhcd_rt.config.args import progress as bar

    quiet = not progress
    own = None
    if executor is None and workers > 1:
        own = executor = cf.ProcessPoolExecutor(workers)
    try:
        if executor is None:
            return [run_point(p) for p in bar(points, desc="runs", unit="run", quiet=quiet)]
        futures = [executor.submit(run_point, p) for p in points]
        for _ in bar(cf.as_completed(futures), desc="runs", unit="run", quiet=quiet,
                     total=len(futures)):
            pass
        rows = []
        for p, f in zip(points, futures, strict=True):
            try:
                row = f.result()
            except Exception as exc:  # a worker's failure, as its cluster reports it
                raise ClusterError(f"a point failed on its worker: {type(exc).__name__}: "
                                   f"{exc}") from None
            rows.append(check_row(p, row))
        return rows
    finally:
        if own is not None:
            own.shutdown()


def robustness(config: str | None = None, duration_s: float = 10.0,
               reference: str | None = None, tracking: str | None = None,
               cases: Iterable[tuple[str, dict[str, dict[str, Any]]]] = CASES,
               workers: int = 1, executor: cf.Executor | None = None,
               progress: bool = False) -> dict[str, Any]:
    """The robustness table: the nominal design against each perturbed plant."""
    from ddhcd_rt.config.params import load_params

    nominal = load_params(config)
    points = []
    for name, factors in cases:
        over = scaled(nominal, factors)
        own_design = "ddm" in factors   # another speed: another sample period, its design
        # a slower shaft delivers less flow: a reference it cannot follow is played
        # slower (the row says by how much) rather than refused
        points.append({"case": name, "config": config, "tracking": tracking,
                       "reference": reference, "duration_s": duration_s,
                       "shape": own_design,
                       "design": over if own_design else {}, "plant": {} if own_design
                       else over})
    rows = run_points(points, workers, executor, progress)
    for r in rows:
        r.pop("config", None)
    ok = all(r["stable"] and r["rms_position_error_m"] <= 1e-3 for r in rows)
    return {"rows": rows, "all_stable": all(r["stable"] for r in rows),
            "worst_rms_position_error_m": max(r.get("rms_position_error_m", math.inf)
                                              for r in rows),
            "ok": ok, "target": "every row stable, RMS <= 1 mm"}


def table_md(result: dict[str, Any]) -> str:
    """The robustness table as Markdown (docs/control.md)."""
    lines = ["| plant | stable | RMS error (mm) | max error (mm) | max rod-pressure error "
             "(bar) | saturated | reference speed |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["rows"]:
        if "rms_position_error_m" not in r:
            why = r.get("error") or r.get("refused", "")
            lines.append(f"| {r['case']} | no ({why}) | | | | | |")
            continue
        lines.append(f"| {r['case']} | {'yes' if r['stable'] else 'no'} | "
                     f"{r['rms_position_error_m'] * 1e3:.2f} | "
                     f"{r['max_position_error_m'] * 1e3:.2f} | "
                     f"{r['max_pressure_error_bar']:.2f} | {r['saturated_fraction']:.3f} | "
                     f"{r['reference_time_scale']:.2f}x |")
    return "\n".join(lines) + "\n"


def sweep(config: str | None = None, q_position: Iterable[float] = (1.0, 5.0, 50.0),
          r_weight: Iterable[float] = (1.0,), volume_l: Iterable[float] = (1.5, 3.0, 6.0),
          precharge: Iterable[float] = (0.8, 1.0, 1.2), duration_s: float = 10.0,
          reference: str | None = None, tracking: str | None = None, workers: int = 1,
          executor: cf.Executor | None = None, progress: bool = False) -> dict[str, Any]:
    """A grid of designs (q_integral_position x r on both banks) x plants (accumulator
    volume in L on both sides x pre-charge factor), each designed for its plant."""
    from ddhcd_rt.config.params import load_params

    nominal = load_params(config)
    a = nominal.accumulator
    points = []
    for q, r, vol, pre in itertools.product(q_position, r_weight, volume_l, precharge):
        over = {"control": {"q_integral_position": float(q), "r_piston": float(r),
                            "r_rod": float(r)},
                "accumulator": {"volume_piston_m3": vol * 1e-3, "volume_rod_m3": vol * 1e-3,
                                "precharge_piston_pa": a.precharge_piston_pa * pre,
                                "precharge_rod_pa": a.precharge_rod_pa * pre}}
        points.append({"q_integral_position": float(q), "r": float(r),
                       "accumulator_volume_l": float(vol), "precharge_factor": float(pre),
                       "config": config, "tracking": tracking, "reference": reference,
                       "duration_s": duration_s, "design": over})
    rows = run_points(points, workers, executor, progress)
    for r in rows:
        r.pop("config", None)
    stable = [r for r in rows if r.get("stable")]
    best = min(stable, key=lambda r: r["rms_position_error_m"]) if stable else None
    return {"rows": rows, "points": len(rows), "stable": len(stable),
            "refused": sum(1 for r in rows if "refused" in r), "best": best}


def write_sweep(result: dict[str, Any], out: Path) -> list[Path]:
    """``sweep.json``, ``sweep.csv`` and the trade-off figure (RMS error against shaft
    energy: a panel per design, a colour per accumulator volume, a marker per pre-charge
    factor) in ``out``."""
    import csv

    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    keys = sorted({k for r in result["rows"] for k in r})
    with (out / "sweep.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(result["rows"])
    files = [out / "sweep.json", out / "sweep.csv"]
    try:
        import matplotlib
    except ImportError:
        return files
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    rows = result["rows"]
    qs = sorted({r["q_integral_position"] for r in rows})
    rs = sorted({r["r"] for r in rows})
    vols = sorted({r["accumulator_volume_l"] for r in rows})
    pres = sorted({r["precharge_factor"] for r in rows})
    markers = "osD^vP*X"
    # a panel per design (q, r), a colour per accumulator volume, a marker per
    # pre-charge factor: every swept parameter tells apart
    fig, axes = plt.subplots(len(rs), len(qs), figsize=(4.2 * len(qs) + 1.5, 3.8 * len(rs)),
                             sharex=True, sharey=True, squeeze=False)
    for i, r_w in enumerate(rs):
        for j, q in enumerate(qs):
            ax = axes[i][j]
            here = [r for r in rows if r["q_integral_position"] == q and r["r"] == r_w]
            for ci, vol in enumerate(vols):
                for mi, pre in enumerate(pres):
                    sel = [r for r in here if r.get("stable")
                           and r["accumulator_volume_l"] == vol and r["precharge_factor"] == pre]
                    ax.scatter([r["shaft_energy_j"] / 1e3 for r in sel],
                               [r["rms_position_error_m"] * 1e3 for r in sel],
                               color=f"C{ci}", marker=markers[mi % len(markers)], s=36)
            refused = sum(1 for r in here if "refused" in r)
            unstable = sum(1 for r in here if not r.get("stable") and "refused" not in r)
            gone = ", ".join(f"{n} {what}" for n, what in ((refused, "refused"),
                                                         (unstable, "not stable")) if n)
            ax.set_title(f"design: q_integral_position {q:g}, r {r_w:g}"
                         + (f" ({gone}: not drawn)" if gone else ""), fontsize=9)
            ax.grid(True, alpha=0.3)
            if i == len(rs) - 1:
                ax.set_xlabel("shaft energy over the run (kJ)")
            if j == 0:
                ax.set_ylabel("RMS position error (mm)")
    handles = ([Line2D([], [], ls="", marker="o", color=f"C{ci}", label=f"{v:g} L")
                for ci, v in enumerate(vols)]
               + [Line2D([], [], ls="", marker=markers[mi % len(markers)], color="0.3",
                         label=f"pre-charge x{p:g}") for mi, p in enumerate(pres)])
    fig.legend(handles=handles, loc="center right", fontsize=8,
               title="accumulator volume,\npre-charge factor", title_fontsize=8)
    fig.suptitle("Design sweep: tracking against energy (each point designed for its "
                 "plant)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 1.4 / (4.2 * len(qs) + 1.5), 1))
    fig.savefig(out / "sweep.png", dpi=150)
    fig.savefig(out / "sweep.svg")
    plt.close(fig)
    return files + [out / "sweep.png", out / "sweep.svg"]
