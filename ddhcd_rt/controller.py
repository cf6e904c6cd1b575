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

from dataclasses import dataclass

import numpy as np

from .gains import C_MEAS, GainSet
from .timing import IDLE, MOTOR, PUMP, decision_chamber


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
    """``step(sample) -> Decisions`` every T_s; swap-free (gain changes: a later issue)."""

    def __init__(self, gains: GainSet, n_chambers: int, reference, p_rod_ref_pa: float,
                 sample_period_s: float) -> None:
        self.g = gains
        self.n = n_chambers
        self.ref = reference
        self.p_rod_ref = p_rod_ref_pa
        self.ts = sample_period_s
        self.full = gains.kind == "full"
        self._Ap, self._Bp, self._L = gains.Ap, gains.Bp, gains.L
        self._K = gains.K_s
        self._norm = gains.norm
        self._C = np.hstack([C_MEAS, np.zeros((3, gains.n_p - 4))])
        self._taps = np.vstack([gains.taps_p, gains.taps_r])  # 2 x (p+1)
        self.reset()

    def reset(self, sample: Sample | None = None) -> None:
        """Start from rest at ``sample`` (or zeros): estimate = measurement, v = 0."""
        p = self.g.p
        self.hist = np.zeros((2, p + 1))      # ubar(k), ubar(k-1), ..., ubar(k-p)
        self.mod = (DeltaSigma(), DeltaSigma())
        self.xi = np.zeros(2)
        self.x_hat = np.zeros(self.g.n_p)
        self.x_prior: np.ndarray | None = None
        self.u = np.zeros(2)
        self.saturated = 0
        if sample is not None:
            x = [sample.pressure_piston_pa, sample.pressure_rod_pa, 0.0, sample.position_m]
            # at rest the accumulators sit at their line pressures
            x += [sample.pressure_piston_pa, sample.pressure_rod_pa][: self.g.n_p - 4]
            self.x_hat = np.array(x) / self._norm
            self.x_prior = self.x_hat.copy()
            self.xi = self.bumpless_integral(self.x_hat)

    def bumpless_integral(self, x_p: np.ndarray) -> np.ndarray:
        """Integral states that make u = 0 at the state x_p (all other states at rest).

        The design model is linear in the absolute (normalised) states, so the LQR steers
        every state to zero; the integral states carry the operating point. Solving
        -K_x x - K_i x_i = 0 for x_i starts (or re-starts) the loop without a bump.
        """
        n_t = self._K.shape[1] - 2
        x_t = np.zeros(n_t)
        n_p, p = self.g.n_p, self.g.p
        x_t[:n_p] = x_p
        if self.full:
            x_t[n_p + 2 * p:] = [self.mod[0].v, self.mod[1].v]
            x_t[n_p:n_p + 2 * p] = np.concatenate([self.hist[0, 1:], self.hist[1, 1:]])
        return np.linalg.solve(self._K[:, n_t:], -self._K[:, :n_t] @ x_t)

    def _flow(self) -> np.ndarray:
        """Bank flows (m^3/s) during the interval that starts at the current sample."""
        return (self._taps * self.hist).sum(axis=1)

    def step(self, s: Sample) -> Decisions:
        y = np.array([s.pressure_piston_pa / self._norm[0], s.pressure_rod_pa / self._norm[1],
                      s.position_m / self._norm[3]])
        if self.x_prior is None:
            self.reset(s)
        # 1. estimate x_p(k|k)
        xp = self.x_prior + self._L @ (y - self._C @ self.x_prior)
        self.x_hat = xp
        # 2. LQR on the augmented state
        t = s.k * self.ts
        r = np.array([self.ref(t) / self._norm[3], self.p_rod_ref / self._norm[1]])
        if self.full:
            x_m = np.concatenate([self.hist[0, 1:], self.hist[1, 1:]])  # ubar(k-1..k-p)
            # Eq. 27: x_d(k+1) = u(k) - n(k), n(k) = ubar(k) - x_d(k), which is the
            # modulator's recursion: x_d(k) is its integrator v(k), the value ubar(k) was
            # quantised from
            x_d = np.array([self.mod[0].v, self.mod[1].v])
            x_s = np.concatenate([xp, x_m, x_d, self.xi])
        else:
            x_s = np.concatenate([xp, self.xi])
        u_raw = -self._K @ x_s
        u = np.clip(u_raw, -1.0, 1.0)
        sat = np.any(u != u_raw)
        self.saturated += int(sat)
        # 3. integral action with anti-windup: no integration while the fraction saturates
        #    in the direction the error would push it further
        e = r - np.array([xp[3], xp[1]])
        if not sat:
            self.xi = self.xi + e
        self.u = u
        # 4. modulators: ubar(k+1) from u(k)
        ub = (self.mod[0].step(u[0]), self.mod[1].step(u[1]))
        # 5. predict x_p(k+1|k) with the flow of interval [k, k+1] (decisions up to k)
        self.x_prior = self._Ap @ xp + self._Bp @ self._flow()
        self.hist = np.roll(self.hist, 1, axis=1)
        self.hist[:, 0] = ub
        k1 = s.k + 1
        return Decisions(k1, decision_chamber(k1, self.n, ub[0]), ub[0],
                         decision_chamber(k1, self.n, ub[1]), ub[1], float(u[0]), float(u[1]))
