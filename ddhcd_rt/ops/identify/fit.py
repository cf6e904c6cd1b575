"""The fit: the parameters of :data:`PARAMETERS` by simulation error, with bounds
(``scipy.optimize.least_squares``, trust-region reflective), on the experiments'
pressures, position and accumulator readings, each over its sensor's scale.

The Jacobian is by forward differences, its columns replayed in parallel threads (the
kernel releases the GIL: ``nogil``), ``workers`` at a time. The accumulator transducers'
offsets enter the residual linearly and are profiled out (the mean misfit of each is
removed, and reported). A parameter's 95 % interval comes from the Jacobian at the
solution, its variance inflated by the residuals' correlation in time (their integrated
autocorrelation: misfits that last a while count as fewer independent samples); a
parameter with a prior (a nameplate value) is also fitted to it, and its interval says
whether the data moved it. One whose interval from the data alone is wider than
``DETERMINED_REL`` of its value is reported undetermined, with the experiment that
would determine it."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params, load_params
from ddhcd_rt.core.physics import bulk_modulus
from ddhcd_rt.ops.identify.experiments import Experiment
from ddhcd_rt.ops.identify.replay import Anchors, Prediction, replay

#: the residuals' scales: the transducers' noise (Pa) and a position misfit (m) that
#: weighs a window's drift about as the pressures' misfit
PRESSURE_SCALE_PA = 0.2e5
POSITION_SCALE_M = 20e-6
DETERMINED_REL = 0.10    # a 95 % interval wider than this share of the value: undetermined
Z95 = 1.96
DIFF_STEP = 0.02         # forward-difference step, relative (the kernel's events are
#                          discrete: a smaller step sees their rounding)


#: an accumulator's volume is its nameplate's: a prior of this relative standard
#: deviation. Above its pre-charge an accumulator's compliance is V_A (p_0 + p_atm)^(1/k)
#: (p + p_atm)^(-1/k - 1) / k: the data determine V_A p_0^(1/k), not the two apart, and
#: the pre-charge stands on the volume (docs/operations.md, "What the fit can tell")
VOLUME_PRIOR_REL = 0.03
#: the Stribeck velocity is the seal type's (a few mm/s): a prior of this relative
#: standard deviation about the config's. The experiments' speeds sweep through the
#: Stribeck range without dwelling at any one, and a free one traded a wide range (2x the
#: specimen's) against the viscous friction (+18 % on one of five specimens)
STRIBECK_VELOCITY_PRIOR_REL = 0.3
VOLUME_HINT = ("an experiment that takes the side's pressure below the pre-charge (the "
               "accumulator empties: its gas volume then shows)")
#: the solver's data rows are over the sensors' scales, one a sample; the intervals
#: count a channel's samples as one over its mean square times its autocorrelation time
#: (70-600 samples at the fit's end): the priors' rows weigh this much more in the solver,
#: as a misfit of that time would weigh them
PRIOR_WEIGHT = 10.0


@dataclass(frozen=True)
class Parameter:
    """One fitted parameter: a config key, its bounds as multiples of the base config's
    value (``additive``: the bounds are the value itself, its unit ``scale``), a prior's
    relative standard deviation (a nameplate value), and what would determine it."""

    section: str
    key: str
    lo: float
    hi: float
    hint: str
    prior_rel: float | None = None
    additive: float = 0.0     # > 0: theta is (value - base) / additive
    #: another parameter's name: theta is this one's value over that one's (its bounds a
    #: ratio: the breakaway friction at least the sliding one)
    over: str | None = None

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"


PARAMETERS: tuple[Parameter, ...] = (
    Parameter("cylinder", "coulomb_friction_n", 0.2, 4.0,
              "a motion that reverses at several speeds"),
    Parameter("cylinder", "stribeck_friction_n", 1.0, 2.0,
              "starts from standstill (stick to slip)", over="cylinder.coulomb_friction_n"),
    Parameter("cylinder", "viscous_friction_ns_per_m", 0.2, 4.0,
              "motion at higher speeds (a faster multisine or moves)"),
    Parameter("cylinder", "stribeck_velocity_m_per_s", 0.2, 5.0,
              "motion at several constant speeds through the friction's minimum (slow "
              "ramps)", prior_rel=STRIBECK_VELOCITY_PRIOR_REL),
    Parameter("cylinder", "bulk_modulus_max_pa", 0.2, 5.0,
              "operating points at higher pressure (the oil's stiffness above the air's)"),
    Parameter("oil", "air_fraction", 0.05, 10.0,
              "operating points at lower pressure (the air's share of the stiffness)"),
    Parameter("accumulator", "precharge_piston_pa", 0.5, 1.5,
              "a move of the piston side's pressure across a wider range"),
    Parameter("accumulator", "precharge_rod_pa", 0.5, 1.5,
              "a move of the rod side's pressure across a wider range (the rod-pressure "
              "reference stepped)"),
    Parameter("accumulator", "volume_piston_m3", 0.5, 2.0, VOLUME_HINT,
              prior_rel=VOLUME_PRIOR_REL),
    Parameter("accumulator", "volume_rod_m3", 0.5, 2.0, VOLUME_HINT,
              prior_rel=VOLUME_PRIOR_REL),
    Parameter("accumulator", "line_coefficient_m3_per_s_sqrt_pa", 0.2, 5.0,
              "faster flows in and out of the accumulators (higher multisine frequencies)"),
    Parameter("ddm", "displacement_piston_bank_m3", 0.7, 1.3,
              "longer motion in one direction"),
    Parameter("ddm", "displacement_rod_bank_m3", 0.7, 1.3,
              "longer motion in one direction"),
    Parameter("cylinder", "load_force_n", -5.0, 5.0,
              "motion in both directions at one position (the offset of the force balance)",
              additive=1000.0),
)


def config_value(params: Params, name: str) -> float:
    """The value of the config key ``name`` ("section.key") in ``params``."""
    sec, key = name.split(".")
    return float(getattr(getattr(params, sec), key))


def values(base: Params, theta: np.ndarray,
           parameters: tuple[Parameter, ...] = PARAMETERS) -> dict[str, float]:
    """Each parameter's config value at ``theta``, by name (its unit)."""
    out: dict[str, float] = {}
    # the ratios after the values they are over (the base's where that is not fitted)
    for p, t in sorted(zip(parameters, theta, strict=True),
                       key=lambda pt: pt[0].over is not None):
        v = config_value(base, p.name)
        if p.over is not None:
            out[p.name] = float(t) * out.get(p.over, config_value(base, p.over))
        else:
            out[p.name] = float(v + t * p.additive if p.additive else v * t)
    return out


def params_for(base: Params, theta: np.ndarray,
               parameters: tuple[Parameter, ...] = PARAMETERS) -> Params:
    """``base`` with each parameter set from ``theta`` (ConfigError if that is no valid
    config)."""
    raw = base.to_dict()
    out = {s: dict(v) for s, v in raw.items()}
    for name, v in values(base, theta, parameters).items():
        sec, key = name.split(".")
        out[sec][key] = v
    return load_params(overrides=out)


def theta0(base: Params, parameters: tuple[Parameter, ...] = PARAMETERS) -> np.ndarray:
    """The start: every parameter at ``base``'s value."""
    return np.array([0.0 if p.additive else
                     config_value(base, p.name) / config_value(base, p.over)
                     if p.over is not None else 1.0 for p in parameters])


@dataclass
class Misfit:
    """One experiment's misfit for a prediction: per channel RMS in SI units, the
    accumulators' offsets profiled out."""

    pressure_piston_pa: float
    pressure_rod_pa: float
    position_m: float
    acc_offset_pa: tuple[float, float]
    acc_rms_pa: tuple[float, float]

    def as_dict(self) -> dict[str, Any]:
        return {"pressure_piston_bar": round(self.pressure_piston_pa / 1e5, 4),
                "pressure_rod_bar": round(self.pressure_rod_pa / 1e5, 4),
                "position_mm": round(self.position_m * 1e3, 4),
                "accumulator_bar": [round(v / 1e5, 4) for v in self.acc_rms_pa],
                "accumulator_offset_bar": [round(v / 1e5, 4) for v in self.acc_offset_pa]}


def residual(ex: Experiment, pred: Prediction) -> tuple[np.ndarray, Misfit]:
    """The scaled residual vector of one experiment (pressures, position, then the
    accumulators' readings, their offsets removed) and its misfit."""
    s = pred.scored
    e_pp = (pred.p_piston - ex.p_piston)[s]
    e_pr = (pred.p_rod - ex.p_rod)[s]
    e_x = (pred.x - ex.x)[s]
    j = ex.acc[:, 0].astype(int)
    ok = s[j] & np.isfinite(pred.acc[:, 0])
    e_a = pred.acc[ok] - ex.acc[ok, 1:]
    off = e_a.mean(axis=0) if e_a.size else np.zeros(2)
    e_a = e_a - off
    r = np.concatenate([e_pp / PRESSURE_SCALE_PA, e_pr / PRESSURE_SCALE_PA,
                        e_x / POSITION_SCALE_M, e_a.ravel() / PRESSURE_SCALE_PA])

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan

    m = Misfit(rms(e_pp), rms(e_pr), rms(e_x), (float(-off[0]), float(-off[1])),
               (rms(e_a[:, 0]) if e_a.size else math.nan,
                rms(e_a[:, 1]) if e_a.size else math.nan))
    return r, m


def _tau(e: np.ndarray) -> float:
    """The integrated autocorrelation time of ``e`` (1 + 2 sum rho, up to rho's first
    zero crossing): how many of its samples count as one independent."""
    if e.size < 20:
        return 1.0
    e = e - e.mean()
    var = float(e @ e)
    if var <= 0:
        return 1.0
    tau = 1.0
    for lag in range(1, min(e.size // 4, 1000)):
        rho = float(e[:-lag] @ e[lag:]) / var
        if rho <= 0:
            break
        tau += 2 * rho
    return tau


def channel_weights(r: np.ndarray, parts: list[int]) -> tuple[np.ndarray, list[float]]:
    """Each residual's weight for the intervals: per channel (``parts``: their lengths,
    in order) one over its mean square times its autocorrelation time (a misfit that
    lasts counts as fewer independent samples); and the times."""
    w = np.empty(r.size)
    taus = []
    at = 0
    for n in parts:
        e = r[at:at + n]
        tau = _tau(e)
        ms = float(np.mean(e ** 2)) if n else 1.0
        w[at:at + n] = 1.0 / max(ms * tau, 1e-12)
        taus.append(tau)
        at += n
    return w, taus


@dataclass
class FitResult:
    theta: np.ndarray
    params: Params
    table: list[dict[str, Any]]
    misfit: dict[str, Misfit]
    evaluations: int
    seconds: float
    status: str
    taus: list[float]     # each channel's autocorrelation time (samples), in order


class Problem:
    """The experiments to fit and how: ``residuals(theta)`` replays every one."""

    def __init__(self, base: Params, experiments: list[Experiment],
                 parameters: tuple[Parameter, ...] = PARAMETERS, workers: int = 2) -> None:
        self.base, self.experiments, self.parameters = base, experiments, parameters
        ts, n = base.ddm.sample_period_s, base.ddm.chambers_per_bank
        self.anchors = [Anchors(ex, ts, n) for ex in experiments]
        self.pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="identify")
        self.evaluations = 0
        self._prior = [(i, p.prior_rel) for i, p in enumerate(parameters) if p.prior_rel]
        self.theta_prior = theta0(base, parameters)

    def data_residuals(self, theta: np.ndarray) -> tuple[np.ndarray, dict[str, Misfit],
                                                          list[int]]:
        params = params_for(self.base, theta, self.parameters)
        self.evaluations += 1
        rs, mis, parts = [], {}, []
        for ex, an in zip(self.experiments, self.anchors, strict=True):
            pred = replay(params, ex, an)
            r, m = residual(ex, pred)
            s = int(pred.scored.sum())   # each of the three full-rate channels' rows
            parts += [s, s, s, r.size - 3 * s]
            rs.append(r)
            mis[ex.name] = m
        return np.concatenate(rs), mis, parts

    def prior_residuals(self, theta: np.ndarray) -> np.ndarray:
        """The priors' rows, weighed against the data's as the intervals weigh them
        for a misfit that lasts (``PRIOR_WEIGHT``)."""
        return np.array([PRIOR_WEIGHT * (theta[i] - self.theta_prior[i]) / rel
                         for i, rel in self._prior])

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        return np.concatenate([self.data_residuals(theta)[0], self.prior_residuals(theta)])

    def jacobian(self, theta: np.ndarray, f0: np.ndarray,
                 lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Forward differences, the columns in parallel (a step that would leave the
        bounds goes the other way)."""
        cols = []
        for i, p in enumerate(self.parameters):
            h = DIFF_STEP * (1.0 if p.additive else max(abs(theta[i]), 0.1))
            t = theta.copy()
            t[i] = t[i] + h if t[i] + h <= hi[i] else t[i] - h
            cols.append((t, t[i] - theta[i]))
        fs = list(self.pool.map(lambda c: self.residuals(c[0]), cols))
        return np.column_stack([(f - f0) / h for f, (_, h) in zip(fs, cols, strict=True)])

    def close(self) -> None:
        self.pool.shutdown(wait=True)


def fit(base: Params, experiments: list[Experiment], *, workers: int = 2,
        max_evaluations: int = 20, progress: Callable[[int, float], None] | None = None,
        parameters: tuple[Parameter, ...] = PARAMETERS) -> FitResult:
    """Fit ``parameters`` to ``experiments`` from ``base``'s values; ``max_evaluations``:
    the solver's iterations at most (each one Jacobian, len(parameters) replays, and
    a trial point); ``progress(iteration, cost)`` after each."""
    from scipy.optimize import least_squares

    t_start = time.perf_counter()
    prob = Problem(base, experiments, parameters, workers)
    lo = np.array([p.lo for p in parameters])
    hi = np.array([p.hi for p in parameters])
    cache: dict[bytes, np.ndarray] = {}
    it = [0]

    def fun(theta: np.ndarray) -> np.ndarray:
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = prob.residuals(theta)
        return cache[key]

    def jac(theta: np.ndarray) -> np.ndarray:
        # forward differences at every iteration: rank-one (Broyden) updates in between
        # ended the solver early on a worse point (docs/operations.md)
        f0 = fun(theta)
        J = prob.jacobian(theta, f0, lo, hi)
        it[0] += 1
        if progress is not None:
            progress(it[0], 0.5 * float(f0 @ f0))
        return J

    try:
        start = np.clip(theta0(base, parameters), lo, hi)
        sol = least_squares(fun, start, jac=jac, bounds=(lo, hi),
                            method="trf", x_scale=1.0, max_nfev=max_evaluations,
                            xtol=1e-3, ftol=1e-4)
        theta = sol.x
        # the solver's last Jacobian is ours at its solution (it takes one at every
        # point it accepts): the intervals' J, not replayed again
        J = sol.jac
        r, mis, parts = prob.data_residuals(theta)
    finally:
        prob.close()
    nd = r.size
    w, taus = channel_weights(r, parts)
    table = []
    # the intervals: with the priors (what RIG.toml carries) and from the data alone
    priors = {i: p.prior_rel for i, p in enumerate(parameters) if p.prior_rel}
    cov = _covariance(J, w, nd, priors)
    params = params_for(base, theta, parameters)
    vals = values(base, theta, parameters)
    for i, p in enumerate(parameters):
        value = vals[p.name]
        # theta's unit in the value's (a ratio's: the other's value, its own spread left
        # out of the interval)
        unit = (p.additive or (vals[p.over] if p.over is not None
                               else config_value(base, p.name)))
        half = Z95 * math.sqrt(max(cov[i, i], 0.0)) * abs(unit)
        # what the data say of it: the others keep their priors, it loses its own
        own = cov if not p.prior_rel else _covariance(
            J, w, nd, {j: r for j, r in priors.items() if j != i})
        half_data = Z95 * math.sqrt(max(own[i, i], 0.0)) * abs(unit)
        ref = abs(value) if not p.additive else max(abs(value), 1.0 * p.additive)
        determined = half_data <= DETERMINED_REL * ref
        row = {"name": p.name, "value": value,
               "base": config_value(base, p.name),
               "ci95": half, "ci95_data": half_data, "determined": bool(determined),
               "at_bound": bool(np.isclose(theta[i], lo[i]) or np.isclose(theta[i], hi[i]))}
        if not determined:
            row["would_determine"] = p.hint
            if p.prior_rel:
                row["note"] = "the data leave it at its prior (the config's value)"
        table.append(row)
    return FitResult(theta, params, table, mis, prob.evaluations,
                     time.perf_counter() - t_start, sol.message, taus)


def _covariance(J: np.ndarray, w: np.ndarray, nd: int,
                priors: dict[int, float]) -> np.ndarray:
    """(J^T W J + P)^-1 in theta: the data rows of J (the first ``nd``) weighted by
    ``w``; P the priors ``priors`` (parameter index: relative standard deviation)."""
    Jd = J[:nd]
    A = (Jd * w[:, None]).T @ Jd
    for i, rel in priors.items():
        A[i, i] += 1.0 / rel ** 2
    return np.linalg.pinv(A)


def effective_bulk_modulus(params: Params, p_gauge: float) -> float:
    """The cylinder side's effective bulk modulus (Pa) at ``p_gauge`` (Pa): its oil's
    beta_max with the entrained air."""
    o = params.oil
    return float(bulk_modulus(p_gauge + o.atmospheric_pressure_pa,
                              params.cylinder.bulk_modulus_max_pa, o.air_fraction,
                              o.air_reference_pressure_pa, o.air_polytropic_exponent))


def predict(params: Params, ex: Experiment, score_from: int = 0
            ) -> tuple[Prediction, Misfit]:
    """``ex`` predicted with ``params`` (anchored as in the fit) and its misfit over
    its samples from ``score_from`` on (the replay runs from its start all the same: the
    accumulators' oil and the chambers come from the model's own run up to there)."""
    an = Anchors(ex, params.ddm.sample_period_s, params.ddm.chambers_per_bank)
    pred = replay(params, ex, an)
    pred.scored[:score_from] = False
    return pred, residual(ex, pred)[1]
