"""Offline closed loop: the runtime controller against the non-linear plant, lock-step.

No CAN: each sample the plant's measurement goes straight to ``Controller.step`` and the
decisions straight back, with the same timing as the HIL loop (decisions for sample k+1
from the measurement of sample k).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.gains import GainSet
from ddhcd_rt.control.guard import ChamberGuard, false_detections
from ddhcd_rt.control.law import Decisions, Sample
from ddhcd_rt.core.timing import BANK_NAMES
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.wire import protocol as proto
from plant_emulator import kernel as K
from plant_emulator.model import Plant
from plant_emulator.specimen import RigSetup, rig_setup

__all__ = ["RigSetup", "rig_setup", "simulate", "SimResult"]

COLUMNS = ("t_s", "position_m", "reference_m", "velocity_m_s", "velocity_est_m_s",
           "pressure_piston_pa", "pressure_rod_pa", "u_piston", "u_rod", "ubar_piston",
           "ubar_rod", "flow_piston_m3s", "flow_rod_m3s", "position_measured_m",
           "shaft_energy_j")
TRANSIENT_S = 1.0


@dataclass
class SimResult:
    records: np.ndarray                     # one row per sample, COLUMNS
    metrics: dict[str, float]
    totals: dict[str, float] = field(default_factory=dict)
    decisions: np.ndarray | None = None     # ubar for sample k+1, per row k
    rod_pressure_reference_pa: float = math.nan
    snapshot: dict[str, float] | None = None  # the totals at ``snapshot_s``
    health: dict[str, Any] = field(default_factory=dict)  # health_report

    def col(self, name: str) -> np.ndarray:
        return self.records[:, COLUMNS.index(name)]


def true_state(plant: Plant, gains: GainSet) -> np.ndarray:
    """The plant's state in the design model's coordinates (normalised)."""
    from ddhcd_rt.core.physics import accumulator_pressure

    m = plant.mech
    x = [m[K.PP], m[K.PR], m[K.V], m[K.X]]
    if gains.n_p == 6:
        a, patm = plant.params.accumulator, plant.params.oil.atmospheric_pressure_pa
        x += [accumulator_pressure(m[K.VOP], a.volume_piston_m3, a.precharge_piston_pa,
                                   a.gas_exponent, patm),
              accumulator_pressure(m[K.VOR], a.volume_rod_m3, a.precharge_rod_pa,
                                   a.gas_exponent, patm)]
    return np.array(x, dtype=float) / gains.norm


def simulate(params: Params, gains: GainSet, reference: str | None = None,
             duration_s: float = 10.0, full_state: bool = False, progress: Any = False,
             start_sample: int = 0, wire: bool = False, shape: bool = False,
             controller_params: Params | None = None,
             snapshot_s: float | None = None, rig: RigSetup | None = None,
             health: str = "off") -> SimResult:
    """Run the closed loop for ``duration_s`` and compute the metrics.

    ``controller_params``: what the controller believes (its reference and the flow check
    use them; default ``params``, the plant's), for a plant that is not the design's.
    ``start_sample``: the controller idles the drive until then and starts there
    (bumpless), as the HIL node does after its first consistent samples. ``wire``: the
    measurements pass through the CAN codec (quantised to the DBC's resolution) exactly as
    the HIL controller receives them. ``snapshot_s``: keep the plant's totals at the sample
    at that time too (``SimResult.snapshot``; a window's energies are the difference).
    ``progress``: True for a bar of its own on a terminal, or a bar (tqdm) of the
    caller's that the run advances by its samples (several runs, one bar). ``rig``: the
    rig that is not its model (a specimen, sensors, chamber faults); the controller keeps
    ``params`` (the design's) and never sees the rig's.
    """
    rig = rig or RigSetup()
    rig_params = rig.rig_params(params)
    plant = rig.plant(params)
    sensors = rig.sensors(rig_params)
    ctl = make_controller(controller_params or params, gains, reference, shape)
    guard = None
    if health != "off":
        guard = ChamberGuard(ctl, controller_params or params, isolate=health == "isolate")
    applied = (0, 0)
    # the accumulators' readings come at the ACCUMULATOR frame's cycle, as from a rig
    acc_every = proto.Codec().every_samples(proto.ACCUMULATOR, plant.sample_period_s)
    codec = proto.Codec() if wire else None
    n = int(round(duration_s / plant.sample_period_s))
    rec = np.empty((n, len(COLUMNS)))
    bar, own_bar = (progress, False) if hasattr(progress, "update") else (None, True)
    if progress is True and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=n, unit="sample", desc="simulate", leave=False)
    k_snap = round(snapshot_s / plant.sample_period_s) if snapshot_s is not None else -1
    snapshot = None
    for k in range(n):
        if k == k_snap:
            snapshot = plant.totals()
        m_true = plant.measure()
        m = sensors.read(m_true)
        if codec is not None:
            p = codec.decode(codec.pressure(k, m.pressure_piston_pa, m.pressure_rod_pa, 0))
            x = codec.decode(codec.position(k, m.position_m, 0)).signals["Position"] * 1e-3
            s = Sample(m.sample, p.signals["PressurePiston"] * 1e5,
                       p.signals["PressureRod"] * 1e5, x)
        else:
            s = Sample(m.sample, m.pressure_piston_pa, m.pressure_rod_pa, m.position_m)
        if k < start_sample:
            plant.apply_sample_decisions(k + 1, 0, 0)
            d = Decisions(k + 1, 0, 0, 0, 0, 0.0, 0.0)
        else:
            if k == start_sample:
                ctl.reset(s)
            d = ctl.step(s, true_state(plant, gains) if full_state else None)
            plant.set_decision(0, d.chamber_piston, d.mode_piston)
            plant.set_decision(1, d.chamber_rod, d.mode_rod)
            if guard is not None:
                # the accumulators' transducers come at the ACCUMULATOR frame's cycle
                p_acc = ((m.pressure_acc_piston_pa, m.pressure_acc_rod_pa)
                         if k % acc_every == 0 else None)
                guard.after_step(k, s.pressure_piston_pa, s.pressure_rod_pa, s.position_m,
                                 applied, p_acc)
        applied = (d.mode_piston, d.mode_rod)
        v0 = plant.acc[K.A_VOL_P], plant.acc[K.A_VOL_R]
        plant.advance_samples(1)
        q = ((plant.acc[K.A_VOL_P] - v0[0]) / plant.sample_period_s,
             (plant.acc[K.A_VOL_R] - v0[1]) / plant.sample_period_s)
        # the true signals: what the rig did, whatever its sensors read
        rec[k] = (m.time_s, s.position_m if sensors.ideal else m_true.position_m,
                  ctl.ref(m.time_s), m.velocity_m_s,
                  ctl.x_hat[2] * gains.norm[2], m_true.pressure_piston_pa,
                  m_true.pressure_rod_pa,
                  d.u_piston, d.u_rod, d.mode_piston, d.mode_rod, q[0], q[1], s.position_m,
                  plant.acc[K.A_SHAFT])
        if bar is not None and k % 50 == 0:
            bar.update(50)
    if bar is not None and own_bar:
        bar.close()
    if k_snap == n:   # a snapshot at the end
        snapshot = plant.totals()
    res = SimResult(rec, {}, plant.totals(),
                    rod_pressure_reference_pa=params.control.rod_pressure_reference_pa,
                    snapshot=snapshot)
    res.metrics = metrics(res, params, ctl.ref.period, ctl.saturated / max(n, 1))
    res.metrics["refused_samples"] = ctl.faults
    res.metrics["reference_time_scale"] = float(getattr(ctl.ref, "s", 1.0))
    e_run = (res.col("position_m") - res.col("reference_m"))[start_sample:]
    res.metrics["rms_position_error_run_m"] = float(np.sqrt(np.mean(e_run ** 2)))
    # as the controller saw it (its sensors' reading): what a HIL controller books
    e_seen = (res.col("position_measured_m") - res.col("reference_m"))[start_sample:]
    res.metrics["rms_position_error_run_measured_m"] = float(np.sqrt(np.mean(e_seen ** 2)))
    res.decisions = rec[:, [COLUMNS.index("ubar_piston"), COLUMNS.index("ubar_rod")]]
    res.health = health_report(guard, plant, rig, params)
    return res


def health_report(guard: Any, plant: Plant, rig: RigSetup, params: Params
                  ) -> dict[str, Any]:
    """What the chamber health monitor found, against what the rig really had: the
    chambers declared failed, the detections of a chamber without a fault, and per
    faulty chamber the strokes from its fault to its detection."""
    out: dict[str, Any] = {"chambers_failed": [], "false_detections": [],
                           "detection_delay_strokes": {}, **rig.as_dict(params)}
    if guard is None:
        out["health"] = "off"
        return out
    out["health"] = guard.mode
    h = guard.health
    faulty = {(BANK_NAMES[b], i): s for s, b, i, _ in plant.faults_started}
    out["chambers_failed"] = [e.as_dict() for e in h.events if not e.recovered]
    out["false_detections"] = false_detections(out["chambers_failed"], faulty)
    for (bank, i), s0 in faulty.items():
        b = BANK_NAMES.index(bank)
        hit = [e for e in h.events if (e.bank, e.index) == (b, i) and e.sample >= s0
               and not e.recovered]
        out["detection_delay_strokes"][f"{bank}:{i}"] = (
            sum(1 for j in h.decided[b][i] if s0 <= j <= hit[0].sample) if hit else None)
    out["skipped_decisions"] = guard.ctl.skipped
    out["fractions"] = h.fractions()
    out["unjudged_tests"] = {"piston": h.unfit[0], "rod": h.unfit[1]}
    return out


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or x.size < n:
        return x.copy()
    k = np.ones(n) / n
    return np.convolve(np.pad(x, (n // 2, n - 1 - n // 2), mode="edge"), k, mode="valid")


def phase_lag_s(t: np.ndarray, r: np.ndarray, y: np.ndarray, frequency_hz: float) -> float:
    """Delay (s) of y behind r at the reference's fundamental: both are fitted by least
    squares with a sin(wt) + b cos(wt) + c, and the phase difference is converted to time
    (in [-T/2, T/2))."""
    w = 2 * math.pi * frequency_hz
    M = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (ar, br, _), *_ = np.linalg.lstsq(M, r, rcond=None)
    (ay, by, _), *_ = np.linalg.lstsq(M, y, rcond=None)
    dphi = math.atan2(br, ar) - math.atan2(by, ay)
    dphi = (dphi + math.pi) % (2 * math.pi) - math.pi
    return dphi / w


def metrics(res: SimResult, params: Params, period_s: float | None, sat_frac: float
            ) -> dict[str, float]:
    t = res.col("t_s")
    ts = t[1] - t[0] if t.size > 1 else params.ddm.sample_period_s
    e = res.col("position_m") - res.col("reference_m")
    after = t >= TRANSIENT_S
    if not after.any():
        after = np.ones_like(t, dtype=bool)
    pe = (res.col("pressure_rod_pa") - params.control.rod_pressure_reference_pa) / 1e5
    v = res.col("velocity_m_s")
    n_smooth = max(1, int(round(0.1 / ts)))
    v_ripple = v - _moving_average(v, n_smooth)
    qp = res.col("flow_piston_m3s")
    q_ripple = qp - _moving_average(qp, n_smooth)
    d = params.ddm
    one_chamber_peak = 0.5 * d.displacement_piston_bank_m3 * d.omega_rad_s
    out = {
        "duration_s": float(t[-1] + ts),
        "rms_position_error_m": float(np.sqrt(np.mean(e ** 2))),
        "max_position_error_m": float(np.abs(e).max()),
        "rms_position_error_after_transient_m": float(np.sqrt(np.mean(e[after] ** 2))),
        "max_pressure_error_bar": float(np.abs(pe[after]).max()),
        "rms_pressure_error_bar": float(np.sqrt(np.mean(pe[after] ** 2))),
        "velocity_ripple_rms_m_s": float(np.sqrt(np.mean(v_ripple[after] ** 2))),
        "estimator_velocity_rms_error_m_s": float(np.sqrt(np.mean(
            (res.col("velocity_est_m_s") - v)[after] ** 2))),
        "flow_ripple_piston_rms_m3s": float(np.sqrt(np.mean(q_ripple[after] ** 2))),
        "flow_ripple_per_chamber_peak": float(np.sqrt(np.mean(q_ripple[after] ** 2))
                                              / one_chamber_peak),
        "saturated_fraction": float(sat_frac),
        # the shaft's and the ports' work, where it went, and the balance's residual
        # (Plant.totals, Plant.energy_balance)
        **{k: v for k, v in res.totals.items()
           if k.endswith("_j") and k not in ("hydraulic_energy_piston_j",
                                             "hydraulic_energy_rod_j", "piston_work_j")},
        **{k: res.totals[k] for k in ("balance_residual", "max_overshoot_bar")
           if k in res.totals},
    }
    if period_s:  # a repeating reference: the lag at its fundamental
        out["phase_lag_s"] = phase_lag_s(t[after], res.col("reference_m")[after],
                                         res.col("position_m")[after], 1.0 / period_s)
    return out


def plot(res: SimResult, path: str, title: str) -> None:
    """Figures 12-13 style, as a paper would print them: position and reference, the
    position error, velocity, pressures with the rod's reference at its value, bank flows,
    decisions (PNG at 150 dpi, and the same as SVG beside it)."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    t = res.col("t_s")
    fig, ax = plt.subplots(6, 1, figsize=(9, 14), sharex=True)
    ax[0].plot(t, res.col("reference_m") * 1e3, "--", label="reference $r$")
    ax[0].plot(t, res.col("position_m") * 1e3, label="position $x_A$")
    ax[0].set_ylabel("$x_A$ (mm)")
    e = (res.col("position_m") - res.col("reference_m")) * 1e3
    ax[1].plot(t, e, lw=0.8, c="C3", label="$x_A - r$")
    ax[1].set_ylabel("error (mm)")
    ax[2].plot(t, res.col("velocity_m_s") * 1e3, label="velocity $\\dot x_A$")
    ax[2].plot(t, res.col("velocity_est_m_s") * 1e3, lw=0.7, label="estimate")
    ax[2].set_ylabel("$\\dot x_A$ (mm/s)")
    ax[3].plot(t, res.col("pressure_piston_pa") / 1e5, label="piston side $p_p$")
    ax[3].plot(t, res.col("pressure_rod_pa") / 1e5, label="rod side $p_r$")
    ax[3].axhline(res.rod_pressure_reference_pa / 1e5, ls="--", c="gray",
                  label=f"rod reference {res.rod_pressure_reference_pa / 1e5:g} bar")
    ax[3].set_ylabel("$p$ (bar)")
    ax[4].plot(t, res.col("flow_piston_m3s") * 6e4, lw=0.6, label="piston bank $Q_p$")
    ax[4].plot(t, res.col("flow_rod_m3s") * 6e4, lw=0.6, label="rod bank $Q_r$")
    ax[4].set_ylabel("$Q$ (L/min)")
    ax[5].step(t, res.col("ubar_piston"), lw=0.5, label="piston bank $\\bar u_p$")
    ax[5].step(t, res.col("ubar_rod") - 3, lw=0.5, label="rod bank $\\bar u_r$ (offset -3)")
    ax[5].plot(t, res.col("u_piston"), lw=1.2, label="$u_p$")
    ax[5].plot(t, res.col("u_rod") - 3, lw=1.2, label="$u_r$ (offset -3)")
    ax[5].set_ylabel("decision / $u$")
    ax[5].set_xlabel("time $t$ (s)")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc="upper right", fontsize=9, framealpha=0.8)
    ax[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    fig.savefig(Path(path).with_suffix(".svg"))
    plt.close(fig)
