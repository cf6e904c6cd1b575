"""The control law at run time: estimator -> LQR with integral action -> delta-sigma
modulators -> one decision per bank. Called once per sample; numpy only.

Timing (docs/protocol.md): ``step`` takes the measurement of sample k and returns the
decisions for sample k+1, the chambers that reach their decision angle then.

State of the design model (Eq. 31), normalised: ``x_s = [x_p, x_m, x_d, x_i]`` with
``x_p = [p_p, p_r, v, x]`` estimated by a steady-state Kalman filter (only p_p, p_r and x
are measured), ``x_m`` the last p decisions per bank and ``x_d`` the modulator
integrators, both known exactly from what was sent (so only x_p is estimated), and
``x_i`` the integrals of the tracking error of [x, p_r]. The reduced design has no x_m,
x_d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ddhcd_rt.control.gains import GainSet
from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP, decision_chamber, motor_slot


@dataclass(frozen=True)
class Sample:
    """One sample's measurement (SI, gauge pressures)."""

    k: int
    pressure_piston_pa: float
    pressure_rod_pa: float
    position_m: float


@dataclass(frozen=True)
class Decisions:
    """The decisions for sample ``k``: per bank the chamber and its mode, and the
    displacement fractions u that produced them (for logs)."""

    k: int
    chamber_piston: int
    mode_piston: int
    chamber_rod: int
    mode_rod: int
    u_piston: float
    u_rod: float
    fault: str = ""   # why the law decided idle instead of running (e.g. "non_finite")


def quantise(v: float) -> int:
    """Two-bit quantiser of the modulator: +1 (pump) if v >= 1/2, -1 (motor) if
    v <= -1/2, else 0 (idle)."""
    if v >= 0.5:
        return PUMP
    if v <= -0.5:
        return MOTOR
    return IDLE


class DeltaSigma:
    """First-order two-bit delta-sigma modulator of one bank (model-notes, Eq. 18):
    v(k) = v(k-1) + u(k-1) - ubar(k-1), ubar(k) = Q(v(k)). Its decisions average to its
    input: the integrator v stays bounded (|v| < 3/2 for |u| <= 1)."""

    __slots__ = ("v", "last")

    def __init__(self) -> None:
        self.v = 0.0
        self.last = IDLE

    def step(self, u: float) -> int:
        """Feed u(k-1) in [-1, 1]; return ubar(k)."""
        self.v += u - self.last
        self.last = quantise(self.v)
        return self.last


class Controller:
    """``step(sample) -> Decisions`` every T_s.

    The augmented state lives in one vector ``xs`` laid out as the design model's
    (Eq. 31): [x_p | ubar_p(k-1..k-p) | ubar_r(k-1..k-p) | v_p, v_r | x_i]; the decision
    history is shifted in place, so a step allocates almost nothing.
    """

    def __init__(self, gains: GainSet, n_chambers: int, reference, p_rod_ref_pa: float,
                 sample_period_s: float) -> None:
        self.n = n_chambers
        self.ref = reference
        self.p_rod_ref = p_rod_ref_pa
        self.ts = sample_period_s
        self.saturated = 0   # samples whose fractions were clipped to [-1, 1]
        self.faults = 0      # samples refused (a non-finite value), decided idle
        self._load(gains)
        self.reset()

    def _load(self, gains: GainSet) -> None:
        self.g = gains
        self.full = gains.kind == "full"
        self._Ap, self._Bp, self._L = gains.Ap, gains.Bp, gains.L
        self._K = gains.K_s
        self._norm = gains.norm
        n_p, p = gains.n_p, gains.p
        self._sl_p = slice(n_p, n_p + p)
        self._sl_r = slice(n_p + p, n_p + 2 * p)
        self._i_v = n_p + 2 * p        # modulator integrators (full design)
        self._tp0, self._tr0 = float(gains.taps_p[0]), float(gains.taps_r[0])
        self._tp, self._tr = gains.taps_p[1:].copy(), gains.taps_r[1:].copy()
        self._bp0, self._bp1 = gains.Bp[:, 0].copy(), gains.Bp[:, 1].copy()

    def adopt(self, gains: GainSet) -> tuple[np.ndarray, np.ndarray]:
        """Swap to ``gains`` between two steps, bumpless; return (u_old, u_new) at the
        present state (equal to round-off).

        The estimate, decision history and modulators stay (same model: the gain set has
        passed ``check_model``); the integral states are solved again so that the new law
        gives the old law's fractions at the present state, as ``bumpless_integral`` does
        for a start. A controller that has not stepped yet simply starts with ``gains``.
        """
        g = self.g
        if (gains.kind, gains.n_p, gains.p, gains.n_states) != (g.kind, g.n_p, g.p,
                                                                g.n_states):
            raise ValueError("adopt: the new gain set has another state layout")
        if not np.allclose(gains.norm, g.norm):
            raise ValueError("adopt: the new gain set has another normalisation")
        if self.x_prior is None:
            self._load(gains)
            self.reset()
            return np.zeros(2), np.zeros(2)
        u_old = -(self._K @ self.xs)
        self._load(gains)
        n_t = self._K.shape[1] - 2
        self.xs[-2:] = np.linalg.solve(self._K[:, n_t:], -u_old - self._K[:, :n_t] @ self.xs[:n_t])
        return u_old, -(self._K @ self.xs)

    # -- state ------------------------------------------------------------------------
    def reset(self, sample: Sample | None = None) -> None:
        """Start from rest at ``sample`` (or zeros): estimate = measurement, no history."""
        g = self.g
        n_hist = 2 * g.p + 2 if self.full else 0
        self.xs = np.zeros(g.n_p + n_hist + 2)
        self.hist_p = np.zeros(g.p)        # used by the reduced design for the flow model
        self.hist_r = np.zeros(g.p)
        self.mod = (DeltaSigma(), DeltaSigma())
        self.ub = [IDLE, IDLE]             # ubar(k): the decisions latched at this sample
        self.u = [0.0, 0.0]
        self.x_hat = np.zeros(g.n_p)
        self.x_prior: np.ndarray | None = None
        if sample is not None:
            x = [sample.pressure_piston_pa, sample.pressure_rod_pa, 0.0, sample.position_m]
            # at rest the accumulators sit at their line pressures
            x += [sample.pressure_piston_pa, sample.pressure_rod_pa][: g.n_p - 4]
            self.x_hat = np.array(x) / self._norm
            self.x_prior = self.x_hat.copy()
            self.xs[: g.n_p] = self.x_hat
            self.xs[-2:] = self.bumpless_integral()

    def bumpless_integral(self) -> np.ndarray:
        """Integral states that make u = 0 at the present state (everything else as is).

        The design model is linear in the absolute (normalised) states, so the LQR steers
        every state to zero; the integral states carry the operating point. Solving
        -K_x x_t - K_i x_i = 0 for x_i starts (or re-starts) the loop without a bump.
        """
        n_t = self._K.shape[1] - 2
        return np.linalg.solve(self._K[:, n_t:], -self._K[:, :n_t] @ self.xs[:n_t])

    def _history(self) -> tuple[np.ndarray, np.ndarray]:
        if self.full:
            return self.xs[self._sl_p], self.xs[self._sl_r]
        return self.hist_p, self.hist_r

    # -- the law ----------------------------------------------------------------------
    def step(self, s: Sample, x_true: np.ndarray | None = None) -> Decisions:
        """Decisions for sample s.k + 1 from the measurement of sample s.k.

        ``x_true`` (normalised plant state) replaces the estimate: the paper's full-state
        case, for offline comparison only.
        """
        if self.x_prior is None:
            self.reset(s)
        t = s.k * self.ts
        r = self.ref(t)
        if not (math.isfinite(s.pressure_piston_pa) and math.isfinite(s.pressure_rod_pa)
                and math.isfinite(s.position_m) and math.isfinite(r)):
            return self._refuse(s, "non_finite")
        nm = self._norm
        xpr = self.x_prior
        # 1. estimate x_p(k|k): current-form Kalman update with y = [p_p, p_r, x]
        innov = np.array([s.pressure_piston_pa / nm[0] - xpr[0],
                          s.pressure_rod_pa / nm[1] - xpr[1],
                          s.position_m / nm[3] - xpr[3]])
        xp = xpr + self._L @ innov if x_true is None else np.asarray(x_true, dtype=float)
        self.x_hat = xp
        n_p = xp.shape[0]
        xs = self.xs
        xs[:n_p] = xp
        if self.full:
            # Eq. 27: x_d(k+1) = u(k) - n(k) with n(k) = ubar(k) - x_d(k) is the modulator's
            # own recursion, so x_d(k) is its integrator v(k)
            xs[self._i_v] = self.mod[0].v
            xs[self._i_v + 1] = self.mod[1].v
        # 2. LQR on the augmented state, saturated to the displacement range
        u_raw = -(self._K @ xs)
        if not (math.isfinite(u_raw[0]) and math.isfinite(u_raw[1])):
            return self._refuse(s, "non_finite")
        u0 = min(1.0, max(-1.0, float(u_raw[0])))
        u1 = min(1.0, max(-1.0, float(u_raw[1])))
        sat = u0 != u_raw[0] or u1 != u_raw[1]
        # 3. integral action, with anti-windup: frozen while a fraction saturates
        if sat:
            self.saturated += 1
        else:
            xs[-2] += r / nm[3] - xp[3]
            xs[-1] += self.p_rod_ref / nm[1] - xp[1]
        self.u = [u0, u1]
        # 4. modulators: ubar(k+1) from u(k)
        ub0, ub1 = self.mod[0].step(u0), self.mod[1].step(u1)
        # 5. predict x_p(k+1|k) with the flow of the interval [k, k+1]
        hp, hr = self._history()
        qp = self._tp0 * self.ub[0] + float(self._tp @ hp)
        qr = self._tr0 * self.ub[1] + float(self._tr @ hr)
        self.x_prior = self._Ap @ xp + self._bp0 * qp + self._bp1 * qr
        # 6. shift the decision history: ubar(k) becomes ubar(k-1) of the next sample
        if hp.size:
            hp[1:] = hp[:-1]
            hp[0] = self.ub[0]
            hr[1:] = hr[:-1]
            hr[0] = self.ub[1]
        self.ub = [ub0, ub1]
        k1 = s.k + 1
        return Decisions(k1, decision_chamber(k1, self.n, ub0), ub0,
                         decision_chamber(k1, self.n, ub1), ub1, u0, u1)

    def _refuse(self, s: Sample, why: str) -> Decisions:
        """Idle both banks for sample s.k + 1 instead of deciding on a non-finite value (a
        measurement, the reference, or the law's own output). The state is not advanced;
        the next step starts again from its measurement (``reset``), bumpless."""
        self.x_prior = None
        self.u = [0.0, 0.0]
        self.faults += 1
        k1 = s.k + 1
        ch = motor_slot(k1, self.n)
        return Decisions(k1, ch, IDLE, ch, IDLE, 0.0, 0.0, fault=why)
