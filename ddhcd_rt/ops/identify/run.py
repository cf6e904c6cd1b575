"""``ddhcd identify DIR --out RIG.toml``: read the commissioning's experiments, fit the
model to the excite step's, validate on an experiment the fit did not see (the verify
step's; without one, the excite's last third, fitted on the rest), write RIG.toml, and
say what was found and what the data could not tell."""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.ops.identify import fit as F
from ddhcd_rt.ops.identify.experiments import Experiment, load_experiments
from ddhcd_rt.ops.identify.replay import WINDOW_SAMPLES
from ddhcd_rt.ops.identify.rigfile import rig_document, sensor_figures, write_rig

#: the validation targets (issue 25): a prediction of the held-out experiment
VALIDATION_PRESSURE_BAR = 2.0
VALIDATION_POSITION_MM = 0.5


def split(experiments: dict[str, Experiment]) -> tuple[Experiment, Experiment, int]:
    """The experiment to fit, the one to validate on, and the sample of it validation
    scores from: verify (all of it); else the excite's last third, fitted on the first
    two (the validation's replay runs the whole excite, so that its accumulators and
    chambers come into the held-out part from the model's own run: a replay begins at
    rest, and a part cut from a running experiment does not)."""
    ex = experiments["excite"]
    if "verify" in experiments:
        return ex, experiments["verify"], 0
    cut = (2 * ex.n) // 3
    held = Experiment("excite[2/3:]", ex.k0, ex.x, ex.p_piston, ex.p_rod, ex.modes, ex.acc,
                      ex.shaft_rpm)
    return ex.part(0, cut, "excite[:2/3]"), held, cut


def identify(directory: Path, base: Params, out: Path | None, *, workers: int = 2,
             max_iterations: int = 20, plot: str | None = None,
             specimen: Any = None,
             progress: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """The whole of ``ddhcd identify``; its summary (RIG.toml written to ``out``)."""
    # what the plot and the check need, before a fit's minutes (a missing extra: exit 4)
    if plot:
        import matplotlib  # noqa: F401
    if specimen is not None:
        import ddhcd_rt.design.lqr  # noqa: F401
    skipped: dict[str, str] = {}
    experiments = load_experiments(directory, base, skipped)
    ahead_s = WINDOW_SAMPLES * base.ddm.sample_period_s   # how far the replay predicts
    fit_ex, val_ex, score_from = split(experiments)
    res = F.fit(base, [fit_ex], workers=workers, max_evaluations=max_iterations,
                progress=progress)
    pred, val = F.predict(res.params, val_ex, score_from)
    _, val_base = F.predict(base, val_ex, score_from)
    p_mean = (float(fit_ex.p_piston.mean()), float(fit_ex.p_rod.mean()))
    bulk = []
    for side, p in zip(("piston", "rod"), p_mean, strict=True):
        bulk.append({"side": side, "pressure_bar": round(p / 1e5, 2),
                     "value_pa": F.effective_bulk_modulus(res.params, p)})
    validation = {
        "experiment": val_ex.name, "samples": val_ex.n - score_from,
        "misfit": val.as_dict(), "misfit_base_config": val_base.as_dict(),
        "ahead_s": ahead_s,
        "targets": {"pressure_rms_bar": VALIDATION_PRESSURE_BAR,
                    "position_rms_mm": VALIDATION_POSITION_MM},
    }
    validation["ok"] = bool(max(val.pressure_piston_pa, val.pressure_rod_pa) / 1e5
                            <= VALIDATION_PRESSURE_BAR
                            and val.position_m * 1e3 <= VALIDATION_POSITION_MM)
    summary: dict[str, Any] = {
        "directory": str(directory), "config_fingerprint": base.fingerprint(),
        "fitted_on": {"experiment": fit_ex.name, "samples": fit_ex.n,
                      "seconds": round(fit_ex.n * base.ddm.sample_period_s, 2)},
        "fit": {"seconds": round(res.seconds, 1), "replays": res.evaluations,
                "status": res.status, "misfit": {k: m.as_dict() for k, m in res.misfit.items()},
                "autocorrelation_samples": [round(t, 1) for t in res.taus]},
        "parameters": res.table,
        "undetermined": [r["name"] for r in res.table if not r["determined"]],
        "effective_bulk_modulus": bulk,
        "validation": validation,
        "skipped": skipped,
    }
    sensors_json = directory / "sensors.json"
    extra = {}
    if sensors_json.exists():
        extra = {"sensors": sensor_figures(json.loads(sensors_json.read_text()))}
    if out is not None:
        header = [f"ddhcd rig config: fitted by ddhcd identify from {directory} on "
                  f"{_dt.date.today().isoformat()}",
                  f"fitted on {fit_ex.name} ({summary['fitted_on']['seconds']} s); "
                  f"validated on {val_ex.name}: pressures "
                  f"{val.pressure_piston_pa / 1e5:.2f} / {val.pressure_rod_pa / 1e5:.2f} bar, "
                  f"position {val.position_m * 1e3:.3f} mm RMS "
                  f"({ahead_s:g} s ahead)",
                  "use: ddhcd design --config THIS -o G.json; ddhcd run --config THIS"]
        write_rig(out, rig_document(res.params, res.table, extra, header))
        summary["output"] = str(out)
    if plot:
        plot_validation(plot, val_ex, pred, base.ddm.sample_period_s, ahead_s)
        summary["plot"] = plot
    if specimen is not None:
        from ddhcd_rt.ops.identify.check import check

        summary["check"] = check(base, res, specimen, p_mean)
    return summary


def plot_validation(path: str, ex: Experiment, pred: F.Prediction, ts: float,
                    ahead_s: float) -> None:
    """Measured against predicted, the held-out experiment: both pressures over time,
    and the position's prediction error (on the scale of the stroke the two lines of the
    position would be one)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(ex.n) * ts
    s = pred.scored
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for ax, meas, p, label in ((axes[0], ex.p_piston, pred.p_piston, "piston side (bar)"),
                               (axes[1], ex.p_rod, pred.p_rod, "rod side (bar)")):
        ax.plot(t, meas * 1e-5, lw=0.6, label="measured")
        ax.plot(t[s], p[s] * 1e-5, lw=0.6, label=f"predicted ({ahead_s:g} s ahead)")
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=8)
    axes[2].plot(t[s], (pred.x - ex.x)[s] * 1e3, lw=0.6, color="C1")
    axes[2].axhline(0.0, color="0.5", lw=0.5)
    axes[2].set_ylabel("position: predicted\n- measured (mm)")
    axes[2].set_xlabel("time (s)")
    fig.suptitle(f"ddhcd identify: {ex.name}, measured and predicted")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
