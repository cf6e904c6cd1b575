"""The energy case: the D-DHCD against valve-controlled drives on the same load and
the same motion (``ddhcd energy``; docs/energy.md).

Per operating point (a load force on the same cylinder): the D-DHCD (the emulator's
plant with the servo controller designed for that load), a proportional valve fed by a
constant-pressure supply (fixed pump, relief valve) and one fed by a load-sensing pump
(:mod:`plant_emulator.valve_drive`); the valve drives' position gain is tuned on the
same plant (the lowest RMS error over a grid), so a saving is never bought with worse
tracking. Every energy is that of one window (the reference's last full period, or the
whole run), taken from each drive's own balance; the saving of the D-DHCD against a
valve drive is 1 - E_DDHCD / E_valve of the prime movers' work.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params, load_params

#: operating points: name and the constant load force against extension (N)
LOADS: dict[str, float] = {"nominal": 0.0, "heavy": 10e3, "light": -2e3}
#: the valve drives' position gains tried (1/s): the reference velocity plus kp x error
KP_GRID = (5.0, 10.0, 20.0, 40.0, 80.0)
DRIVES = ("ddhcd", "valve_load_sensing", "valve_constant_pressure")
#: loss and storage kinds, common to every drive (the stacked bars)
KINDS = ("ddm_valves", "idle", "lines", "throttling", "relief", "friction", "stored",
         "residual")


def window_for(ref: Any, duration_s: float) -> tuple[float, float]:
    """The reference's last full period within the run when the run holds more than one
    (the first is the fade-in), else the whole run."""
    period = getattr(ref, "period", None)
    if period and duration_s >= 2.0 * period - 1e-9:
        return duration_s - period, duration_s
    return 0.0, duration_s


#: the velocity ripple every drive's tuning must keep within (m/s RMS): a valve drive's
#: gain is the best-tracking one under it (docs/energy.md, "The valve drives' position
#: loop")
RIPPLE_BOUND_M_S = 3e-3


def ripple(t: np.ndarray, v: np.ndarray, r: np.ndarray, window: tuple[float, float]
           ) -> float:
    """The velocity ripple over the window (m/s): the RMS of the piston's velocity less
    the reference's (its derivative from the sampled reference, which is smooth)."""
    inside = (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)
    dv = v - np.gradient(r, t)
    w = dv[inside] if inside.any() else dv
    return float(np.sqrt(np.mean(w ** 2)))


def _tracking(t: np.ndarray, e: np.ndarray, window: tuple[float, float]) -> dict[str, float]:
    inside = (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)
    w = e[inside] if inside.any() else e
    return {"rms_error_m": float(np.sqrt(np.mean(w ** 2))),
            "max_error_m": float(np.abs(w).max())}


def ddhcd_drive(params: Params, ref_name: str | None, duration_s: float,
                window: tuple[float, float]) -> dict[str, Any]:
    """The D-DHCD over the window: the emulator's plant, the servo gains for this load."""
    from ddhcd_rt.control.gains import validate
    from ddhcd_rt.design.lqr import design
    from ddhcd_rt.ops.simulate import simulate
    from plant_emulator.model import Plant

    gains = validate(design(params), params.fingerprint(), params.ddm.sample_period_s)
    res = simulate(params, gains, ref_name, duration_s, shape=True, snapshot_s=window[0])
    t0 = res.snapshot or {}

    def d(key: str) -> float:
        return res.totals[key] - t0.get(key, 0.0)

    shaft, supply = d("shaft_energy_j"), d("low_pressure_supply_j")
    idle = d("valve_loss_idle_j")
    stored = sum(d(k) for k in Plant.STORED_TERMS)
    kinds = {"ddm_valves": d("valve_loss_j") - idle, "idle": idle,
             "lines": d("accumulator_line_loss_j"), "throttling": 0.0,
             "relief": d("relief_loss_j"), "friction": d("friction_loss_j"),
             "stored": stored}
    energy = shaft + supply
    kinds["residual"] = energy - sum(kinds.values())
    t = res.col("t_s")
    sel = (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)
    # the shaft's cumulative energy at the end of each sample that starts in the window,
    # led by the snapshot at its start; the low-pressure supply is booked as it is
    starts = (t >= window[0] - 1e-9) & (t < window[1] - 1e-9)
    e_shaft = np.concatenate([[t0.get("shaft_energy_j", 0.0)],
                              res.col("shaft_energy_j")[starts]])
    el = electric_input(e_shaft)
    el = {**el, "regenerating": el["regenerating"] + supply,
          "not_regenerating": el["not_regenerating"] + supply}
    return {
        "input_j": energy, "shaft_j": shaft, "low_pressure_supply_j": supply,
        "electric_j": el,
        "kinds_j": kinds, "balance_residual": abs(kinds["residual"]) / abs(energy),
        **_tracking(t, res.col("position_m") - res.col("reference_m"), window),
        "velocity_ripple_m_s": ripple(t, res.col("velocity_m_s"), res.col("reference_m"),
                                      window),
        "reference_time_scale": res.metrics["reference_time_scale"],
        "max_overshoot_bar": res.metrics.get("max_overshoot_bar"),
        "trace": {"t_s": t[sel], "supply_pa": None,
                  "piston_pa": res.col("pressure_piston_pa")[sel],
                  "rod_pa": res.col("pressure_rod_pa")[sel],
                  "position_m": res.col("position_m")[sel]},
    }


def _valve_summary(run: Any, window: tuple[float, float]) -> dict[str, Any]:
    from plant_emulator.valve_drive import E_PUMP, PA, PB, PS, STORED_TERMS, V, X

    e = run.energy
    kinds = {"ddm_valves": 0.0, "idle": 0.0, "lines": 0.0,
             "throttling": e["throttling_loss_j"], "relief": e["relief_loss_j"],
             "friction": e["friction_loss_j"],
             "stored": sum(e[k] for k in STORED_TERMS)}
    kinds["residual"] = e["pump_j"] - sum(kinds.values())
    sel = (run.t >= window[0] - 1e-9) & (run.t <= window[1] + 1e-9)
    return {
        "input_j": e["pump_j"], "kinds_j": kinds,
        "electric_j": electric_input(run.col(E_PUMP)[sel]),
        "balance_residual": abs(kinds["residual"]) / abs(e["pump_j"]),
        **_tracking(run.t, run.error, window),
        "velocity_ripple_m_s": ripple(run.t, run.col(V), run.reference, window),
        "kp_per_s": run.kp_per_s,
        "relief_pa": run.relief_pa if math.isfinite(run.relief_pa) else None,
        "pump_flow_m3_s": run.pump_flow_m3_s if math.isfinite(run.pump_flow_m3_s) else None,
        "max_supply_pa": float(run.col(PS).max()),
        "trace": {"t_s": run.t[sel], "supply_pa": run.col(PS)[sel],
                  "piston_pa": run.col(PA)[sel], "rod_pa": run.col(PB)[sel],
                  "position_m": run.col(X)[sel]},
    }


def _tuned(params: Params, supply: str, jet: Any, duration_s: float,
           window: tuple[float, float], kps: tuple[float, ...],
           tick: Callable[[str], None] = lambda what: None, **kw: Any) -> Any:
    """The run with the lowest RMS error over the window among the gains ``kps`` whose
    velocity ripple is within ``RIPPLE_BOUND_M_S`` (a gain that tracks by oscillating
    is not a fair opponent), or the least rippling one when none is (``tick(what)``
    after each run)."""
    from plant_emulator.valve_drive import V, ValveDrive

    runs = []
    for kp in kps:
        run = ValveDrive(params, supply, kp, **kw).run(jet, duration_s, window)
        tick(f"{supply} kp {kp:g}")
        runs.append((_tracking(run.t, run.error, window)["rms_error_m"],
                     ripple(run.t, run.col(V), run.reference, window), run))
    within = [r for r in runs if r[1] <= RIPPLE_BOUND_M_S]
    if within:
        return min(within, key=lambda r: r[0])[2]
    return min(runs, key=lambda r: r[1])[2]


def peak_pump_flow(params: Params, jet: Any, duration_s: float, n: int = 4000) -> float:
    """The highest flow the motion asks of a valve drive's pump (m^3/s): A_p v extending,
    A_r |v| retracting."""
    c = params.cylinder
    vs = np.array([jet(t)[1] for t in np.linspace(0.0, duration_s, n)])
    return float(np.max(np.where(vs >= 0.0, c.area_piston_m2 * vs, -c.area_rod_m2 * vs)))


def operating_point(config: str | None, name: str, force_n: float, reference: str | None,
                    duration_s: float | None, kps: tuple[float, ...] = KP_GRID,
                    tick: Callable[[str], None] = lambda what: None) -> dict[str, Any]:
    """One load: the three drives, their balances, tracking and the savings.
    ``duration_s`` None: two periods of the reference as it is played (the window is the
    second), or 10 s for one that does not repeat. ``tick(what)`` after each of its
    ``runs_per_point(kps)`` runs."""
    from ddhcd_rt.control.feedforward import fit_reference
    from ddhcd_rt.control.references import position_reference

    params = load_params(config, {"cylinder": {"load_force_n": force_n}})
    ref, _ = fit_reference(params, position_reference(params, reference), shape=True)
    if duration_s is None:
        duration_s = 2.0 * ref.period if getattr(ref, "period", None) else 10.0
    window = window_for(ref, duration_s)
    dd = ddhcd_drive(params, reference, duration_s, window)
    tick("D-DHCD")
    ls = _valve_summary(_tuned(params, "load_sensing", ref.jet, duration_s, window, kps,
                               tick=tick), window)
    vd = params.valve_drive
    relief = ls["max_supply_pa"] + vd.relief_margin_pa
    q_pump = vd.pump_flow_margin * peak_pump_flow(params, ref.jet, duration_s)
    cp = _valve_summary(_tuned(params, "constant_pressure", ref.jet, duration_s, window, kps,
                               tick=tick, relief_pa=relief, pump_flow_m3_s=q_pump), window)
    drives = {"ddhcd": dd, "valve_load_sensing": ls, "valve_constant_pressure": cp}
    return {
        "name": name, "load_force_n": force_n, "duration_s": duration_s,
        "window_s": list(window),
        "drives": drives,
        "saving_vs_load_sensing": saving(dd["input_j"], ls["input_j"]),
        "saving_vs_constant_pressure": saving(dd["input_j"], cp["input_j"]),
        # from the grid, through the same electric drive on every pump shaft
        "electric_saving_vs_load_sensing": _electric_savings(dd, ls),
        "electric_saving_vs_constant_pressure": _electric_savings(dd, cp),
    }


def runs_per_point(kps: tuple[float, ...]) -> int:
    """The closed-loop runs of one operating point: the D-DHCD's, and each gain of
    ``kps`` for each of the two valve drives."""
    return 1 + 2 * len(kps)


#: the electric drive of every pump shaft, alike for all drives: an induction motor and
#: its inverter, each way (docs/energy.md, "The electric drive")
MOTOR_EFFICIENCY = 0.90      # electric -> shaft, motoring
GENERATOR_EFFICIENCY = 0.90  # shaft -> electric, regenerating (the inverter feeds back)


def electric_input(energy_j: np.ndarray, motor_efficiency: float = MOTOR_EFFICIENCY,
                   generator_efficiency: float = GENERATOR_EFFICIENCY) -> dict[str, float]:
    """The electric energy (J) a shaft whose cumulative energy over the window is
    ``energy_j`` (one value a sample, J) takes from the grid: the shaft power's positive
    part through the motor, its negative part (the machine motoring back) through the
    generator when the drive regenerates, or burnt in a brake resistor when it does not."""
    de = np.diff(np.asarray(energy_j, dtype=float))
    into = float(de[de > 0.0].sum())
    back = float(-de[de < 0.0].sum()) + 0.0   # + 0.0: never -0.0 when nothing came back
    return {"regenerating": into / motor_efficiency - back * generator_efficiency,
            "not_regenerating": into / motor_efficiency,
            "shaft_in_j": into, "shaft_back_j": back}


def _electric_savings(dd: dict[str, Any], valve: dict[str, Any]) -> dict[str, float]:
    return {k: saving(dd["electric_j"][k], valve["electric_j"][k])
            for k in ("regenerating", "not_regenerating")}


def saving(e_ddhcd: float, e_valve: float) -> float:
    """1 - E_DDHCD / E_valve: the fraction of the valve drive's input the D-DHCD saves."""
    return 1.0 - e_ddhcd / e_valve


def energy_case(config: str | None = None, reference: str | None = None,
                duration_s: float | None = None, loads: tuple[str, ...] = tuple(LOADS),
                kps: tuple[float, ...] = KP_GRID, progress: bool = False) -> dict[str, Any]:
    """Every operating point in ``loads`` (names of :data:`LOADS`); with ``progress``, a
    bar on a terminal over all their runs (the D-DHCD's and each valve drive's gain)."""
    from ddhcd_rt.config.args import progress as bar_of

    bar = bar_of(None, desc="energy", unit="run", quiet=not progress,
                 total=len(loads) * runs_per_point(kps))
    points = []
    for name in loads:
        def tick(what: str, name: str = name) -> None:
            if bar is not None:
                bar.set_postfix_str(f"{name}: {what}", refresh=False)
                bar.update(1)

        points.append(operating_point(config, name, LOADS[name], reference, duration_s, kps,
                                      tick=tick))
    if bar is not None:
        bar.close()
    return {"reference": reference or load_params(config).reference.name,
            "points": points}


def without_traces(res: dict[str, Any]) -> dict[str, Any]:
    """The result without the pressure traces (the JSON a user reads)."""
    out = dict(res, points=[])
    for p in res["points"]:
        q = dict(p, drives={k: {kk: vv for kk, vv in d.items() if kk != "trace"}
                            for k, d in p["drives"].items()})
        out["points"].append(q)
    return out


LABELS = {"ddhcd": "D-DHCD", "valve_load_sensing": "valve, load sensing",
          "valve_constant_pressure": "valve, constant pressure"}


def summary_md(res: dict[str, Any]) -> str:
    lines = [f"# The energy case: reference {res['reference']!r}",
             "", "Energies over the window (J), from each drive's own balance; the input is "
             "the prime movers' work (D-DHCD: shaft + low-pressure supply; valve drives: "
             "the pump).", ""]
    for p in res["points"]:
        w0, w1 = p["window_s"]
        lines += [f"## {p['name']}: load force {p['load_force_n']:g} N "
                  f"(window {w0:.4g}-{w1:.4g} s of {p['duration_s']:.4g} s; the reference "
                  f"played at {p['drives']['ddhcd']['reference_time_scale']:.2f}x)", "",
                  "| drive | input (J) | " + " | ".join(KINDS) + " | balance residual | "
                  "RMS error (mm) | max error (mm) | velocity ripple (mm/s) | k_p (1/s) |",
                  "| --- " * (len(KINDS) + 7) + "|"]
        for k in DRIVES:
            d = p["drives"][k]
            lines.append(f"| {LABELS[k]} | {d['input_j']:.0f} | "
                         + " | ".join(f"{d['kinds_j'][kind]:.0f}" for kind in KINDS)
                         + f" | {d['balance_residual']:.1e} | {d['rms_error_m'] * 1e3:.3f} | "
                         f"{d['max_error_m'] * 1e3:.3f} | "
                         f"{d['velocity_ripple_m_s'] * 1e3:.2f} | "
                         + (f"{d['kp_per_s']:g} |" if "kp_per_s" in d else "- |"))
        lines += ["", f"Saving of the D-DHCD: {p['saving_vs_load_sensing'] * 100:.0f} % against "
                  f"load sensing, {p['saving_vs_constant_pressure'] * 100:.0f} % against "
                  "constant pressure.", ""]
        if "electric_saving_vs_load_sensing" in p:
            els, elc = (p["electric_saving_vs_load_sensing"],
                        p["electric_saving_vs_constant_pressure"])
            lines += [f"From the grid, each pump shaft driven by a motor of "
                      f"{MOTOR_EFFICIENCY:.0%} (and {GENERATOR_EFFICIENCY:.0%} back when it "
                      "regenerates):", "",
                      "| drive | electric, regenerating (J) | electric, not regenerating (J) "
                      "| shaft in / back (J) |", "| --- | --- | --- | --- |"]
            for k in DRIVES:
                e = p["drives"][k]["electric_j"]
                lines.append(f"| {LABELS[k]} | {e['regenerating']:.0f} | "
                             f"{e['not_regenerating']:.0f} | {e['shaft_in_j']:.0f} / "
                             f"{e['shaft_back_j']:.0f} |")
            lines += ["", f"Saving of the D-DHCD from the grid: regenerating "
                      f"{els['regenerating'] * 100:.0f} % against load sensing and "
                      f"{elc['regenerating'] * 100:.0f} % against constant pressure; not "
                      f"regenerating {els['not_regenerating'] * 100:.0f} % and "
                      f"{elc['not_regenerating'] * 100:.0f} %.", ""]
    return "\n".join(lines)


def write_report(res: dict[str, Any], out: Path) -> list[Path]:
    """``energy.json``, ``summary.md``, ``energy_losses.png`` (stacked bars of the kinds
    per drive and load) and ``energy_pressures.png`` (supply and load pressures over the
    window, nominal load); the figures also as SVG."""
    import json

    from ddhcd_rt.config.args import json_safe

    files = [out / "energy.json", out / "summary.md"]
    files[0].write_text(json.dumps(json_safe(without_traces(res)), indent=2, sort_keys=True))
    files[1].write_text(summary_md(res))
    files += _figures(res, out)
    return files


def _saving_text(saving_: float, against: str) -> str:
    """``saves 14 % against LS`` or ``uses 19 % more than LS`` (a negative saving)."""
    return (f"saves {saving_ * 100:.0f} % against {against}" if saving_ >= 0
            else f"uses {-saving_ * 100:.0f} % more than {against}")


#: the kinds stacked as losses; the signed ones (stored, residual) are drawn apart
LOSS_KINDS = tuple(k for k in KINDS if k not in ("stored", "residual"))


def _figures(res: dict[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = res["points"]
    fig, axes = plt.subplots(1, len(pts), figsize=(4.4 * len(pts), 4.8), sharey=True,
                             squeeze=False)
    colors = plt.get_cmap("tab10")
    for ax, p in zip(axes[0], pts, strict=True):
        xs = np.arange(len(DRIVES))
        bottom = np.zeros(len(DRIVES))
        for j, kind in enumerate(LOSS_KINDS):
            vals = np.array([p["drives"][d]["kinds_j"][kind] for d in DRIVES]) / 1e3
            ax.bar(xs - 0.1, vals, width=0.5, bottom=bottom, color=colors(j),
                   label=kind.replace("_", " "))
            bottom += vals
        # stored (signed: oil given back to the accumulators is negative) and the
        # balance's residual as thin bars of their own beside each drive's losses
        for off, kind, hatch in ((0.24, "stored", "//"), (0.38, "residual", "..")):
            vals = np.array([p["drives"][d]["kinds_j"][kind] for d in DRIVES]) / 1e3
            ax.bar(xs + off, vals, width=0.13, color="white", edgecolor="0.3",
                   hatch=hatch, label=f"{kind} (signed, apart)")
        ax.scatter(xs - 0.1, [p["drives"][d]["input_j"] / 1e3 for d in DRIVES], color="k",
                   marker="_", s=500, zorder=3, label="input $E_{in}$")
        ax.axhline(0.0, color="0.3", lw=0.6)
        ax.set_xticks(xs, ["D-DHCD", "valve\nload sensing", "valve\nconst. pressure"])
        ax.set_title(f"{p['name']} load ({p['load_force_n'] / 1e3:+g} kN)")
        ax.text(0.03, 0.97, "D-DHCD " + _saving_text(p["saving_vs_load_sensing"], "LS")
                + "\nand " + _saving_text(p["saving_vs_constant_pressure"], "const. p"),
                transform=ax.transAxes, va="top", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "0.7"})
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("energy over the window (kJ)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7,
               frameon=False)   # below the panels: never over a bar
    w0, w1 = pts[0]["window_s"]
    fig.suptitle(f"Energy by kind over the window ({w0:g}-{w1:g} s), reference "
                 f"{res['reference']!r}: losses stacked, stored and residual apart",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    f1 = out / "energy_losses.png"
    fig.savefig(f1, dpi=150)
    fig.savefig(f1.with_suffix(".svg"))
    plt.close(fig)
    nominal = next((p for p in pts if p["name"] == "nominal"), pts[0])
    fig, axes = plt.subplots(len(DRIVES), 1, figsize=(8, 8.5), sharex=True)
    for ax, d in zip(axes, DRIVES, strict=True):
        tr = nominal["drives"][d]["trace"]
        if tr["supply_pa"] is not None:
            ax.plot(tr["t_s"], np.asarray(tr["supply_pa"]) / 1e5, color="C2",
                    label="supply $p_s$")
        # one colour per quantity in every panel (the D-DHCD has no supply line)
        ax.plot(tr["t_s"], np.asarray(tr["piston_pa"]) / 1e5, color="C0",
                label="piston side $p_p$")
        ax.plot(tr["t_s"], np.asarray(tr["rod_pa"]) / 1e5, color="C1", label="rod side $p_r$")
        ax.set_ylabel("$p$ (bar)")
        ax.set_title(LABELS[d], fontsize=10)
        ax.grid(alpha=0.3)
        if tr.get("position_m") is not None:
            ax2 = ax.twinx()
            ax2.plot(tr["t_s"], np.asarray(tr["position_m"]) * 1e3, color="0.4", lw=0.8,
                     ls="--", label="position $x_A$")
            ax2.set_ylabel("$x_A$ (mm)", color="0.4")
            lines = ax.get_legend_handles_labels()
            more = ax2.get_legend_handles_labels()
            ax.legend(lines[0] + more[0], lines[1] + more[1], fontsize=8, loc="best")
        else:
            ax.legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("time $t$ (s)")
    fig.suptitle(f"Supply and cylinder pressures over the cycle, {nominal['name']} load "
                 f"({nominal['load_force_n'] / 1e3:+g} kN), reference {res['reference']!r}",
                 fontsize=10)
    fig.tight_layout()
    f2 = out / "energy_pressures.png"
    fig.savefig(f2, dpi=150)
    fig.savefig(f2.with_suffix(".svg"))
    plt.close(fig)
    return [f1, f1.with_suffix(".svg"), f2, f2.with_suffix(".svg")]
