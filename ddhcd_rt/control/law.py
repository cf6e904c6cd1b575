"""The control law at run time: estimator -> LQR with integral action -> delta-sigma
modulators -> one decision per bank. Called once per sample; plain floats in the loop,
numpy only for the rare linear solves (a start, a gain swap).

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

import importlib
import math
from collections.abc import Callable
from types import ModuleType
from typing import NamedTuple

import numpy as np

from ddhcd_rt.config.args import LAWS
from ddhcd_rt.control.gains import GainSet
from ddhcd_rt.control.references import as_trajectory
from ddhcd_rt.core.errors import ConfigError
from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP, decision_chamber, motor_slot

#: the servo form's bumpless start/switch: its bias decays with this many samples (0.1 s)
BUMP_SAMPLES = 50
#: the bias of a resume from a tracked hold (``Controller.resume``) decays with this many
#: samples: there the estimate and the integral states are valid, the error the hold let
#: grow is real, and the shorter the decay the less it costs (docs/control.md, "Re-entry")
RESUME_BUMP_SAMPLES = 1

#: the compiled law's interface version (``_lawcore.c``'s LAWCORE_ABI); a module of
#: another is not used
LAWCORE_ABI = 2
#: rows of the ring of per-sample values the compiled law reads (more than any plan)
RING = 64


def load_compiled(name: str = "ddhcd_rt.control._lawcore") -> tuple[ModuleType | None, str]:
    """The compiled law's module and why it is (not) used: built by pip at install
    (setup.py); absent (no compiler then), unloadable (another build's, corrupt) or of
    another interface, the pure-Python law runs and the reason says so. Never raises."""
    try:
        mod = importlib.import_module(name)
    except Exception as exc:   # ImportError, or what a broken module's init raised
        return None, f"no compiled law ({type(exc).__name__}: {exc})"
    abi = getattr(mod, "ABI", None)
    if abi != LAWCORE_ABI or not hasattr(mod, "Core"):
        return None, f"the compiled law {name} is of interface {abi}, not {LAWCORE_ABI}"
    return mod, f"compiled ({getattr(mod, '__file__', name)})"


_LAWCORE, LAWCORE_WHY = load_compiled()


class Sample(NamedTuple):
    """One sample's measurement (SI, gauge pressures)."""

    k: int
    pressure_piston_pa: float
    pressure_rod_pa: float
    position_m: float


class Decisions(NamedTuple):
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

    One step is one matrix-vector product. The state lives in a work vector
    ``w = [x_prior | ubar_p(k-1..k-p) | ubar_r(k-1..k-p) | v_p, v_r | x_i | y | ubar(k)]``
    (normalised; the histories newest first), and ``M`` maps it to
    ``[x_p(k|k) | -K x_s | w(k+1), its linear part]``: the current-form Kalman update
    ``x = (I - M C) x_prior + M y``, the LQR fractions on the augmented state of Eq. 31
    (with ``x``, the histories, the modulators' integrators, Eq. 27, and the integral
    states), and of the next work vector everything that is linear: the prediction
    ``A_p x + B_p (taps . [ubar(k), history])``, the histories shifted, ``v - ubar(k)``,
    the integral states. What is not linear is scalar: saturation, integral action with
    anti-windup, the modulators' ``+ u`` and quantiser (the two-bit delta-sigma modulator
    of ``DeltaSigma``, inline). A step costs a few microseconds, so that the plan
    (``plan``: the same step, run forward on the predicted measurements) fits the
    sample's budget too.
    """

    def __init__(self, gains: GainSet, n_chambers: int, reference, p_rod_ref_pa: float,
                 sample_period_s: float,
                 rod_reference: Callable[[float], tuple[float, float]] | None = None,
                 law: str = "auto", compiled: ModuleType | None = None) -> None:
        if law not in LAWS:
            raise ConfigError(f"law {law!r}: one of {', '.join(LAWS)}")
        mod = compiled if compiled is not None else _LAWCORE
        if law == "compiled" and mod is None:
            raise ConfigError(f"law 'compiled': {LAWCORE_WHY} (law 'auto' runs the "
                              "pure-Python law then)")
        #: the compiled law's module (None: the pure-Python law runs), and which runs
        self._lawcore = mod if law != "python" else None
        self.law = "compiled" if self._lawcore is not None else "python"
        self.law_why = ("the pure-Python law, asked for" if law == "python" else
                        LAWCORE_WHY if compiled is None else "compiled (given)")
        self.n = n_chambers
        self.ref = as_trajectory(reference)
        self.p_rod_ref = p_rod_ref_pa
        # a rod-pressure reference that moves (t -> (p_r*, dp_r*/dt), Pa and Pa/s: the
        # identification experiments'); None: p_rod_ref_pa, held
        self.rod_reference = rod_reference
        self.ts = sample_period_s
        self.saturated = 0   # samples whose fractions were clipped to [-1, 1]
        self.faults = 0      # samples refused (a non-finite value), decided idle
        # chamber isolation (docs/control.md, "Chamber health"): per bank the chambers
        # never to be asked to stroke, the sample until which one may stroke once more (a
        # probe), and the fraction limit of the reduced capacity
        self.isolated: tuple[set[int], set[int]] = (set(), set())
        self.probe_until: tuple[dict[int, int], dict[int, int]] = ({}, {})
        self.limit = [1.0, 1.0]
        self.skipped = 0     # decisions that went to an isolated chamber's slot: idled
        self._load(gains)
        self.reset()

    def _load(self, gains: GainSet) -> None:
        self.g = gains
        self.full = gains.kind == "full"
        n_p, p = gains.n_p, gains.p
        self._n_p, self._p = n_p, p
        self._K = gains.K_s
        self._norm = gains.norm
        self._nm = tuple(float(v) for v in gains.norm)
        # the work vector's layout
        self._ihp = slice(n_p, n_p + p)
        self._ihr = slice(n_p + p, n_p + 2 * p)
        self._iv = n_p + 2 * p
        self._ixi = self._iv + 2
        self._iy = self._ixi + 2
        self._iub = self._iy + 3
        n_w = self._iub + 2
        C = np.zeros((3, n_p))
        C[0, 0] = C[1, 1] = C[2, 3] = 1.0
        L = gains.L
        # x_p(k|k) = (I - L C) x_prior + L y
        X = np.zeros((n_p, n_w))
        X[:, :n_p] = np.eye(n_p) - L @ C
        X[:, self._iy:self._iy + 3] = L
        # the augmented state x_s as a map of w (Eq. 31 layout)
        n_t = self._K.shape[1] - 2
        S = np.zeros((n_t + 2, n_w))
        S[:n_p] = X
        if self.full:
            S[n_p:n_p + 2 * p, n_p:n_p + 2 * p] = np.eye(2 * p)
            S[n_p + 2 * p:n_t, self._iv:self._iv + 2] = np.eye(2)
        S[n_t:, self._ixi:self._ixi + 2] = np.eye(2)
        # the flows of [k, k+1] (Eq. 24): tap 0 on ubar(k), the rest on the histories
        T = np.zeros((2, n_w))
        T[0, self._iub], T[1, self._iub + 1] = gains.taps_p[0], gains.taps_r[0]
        T[0, self._ihp], T[1, self._ihr] = gains.taps_p[1:], gains.taps_r[1:]
        # the linear part of w(k+1)
        F = np.zeros((n_w, n_w))
        F[:n_p] = gains.Ap @ X + gains.Bp @ T
        for bank, hist in enumerate((self._ihp, self._ihr)):
            a, b = hist.start, hist.stop
            if b > a:
                F[a, self._iub + bank] = 1.0                   # ubar(k) becomes ubar(k-1)
                F[a + 1:b, a:b - 1] = np.eye(b - a - 1)       # the rest move one back
            iv = self._iv + bank
            F[iv, iv], F[iv, self._iub + bank] = 1.0, -1.0     # v(k) - ubar(k) (+ u(k))
            F[self._ixi + bank, self._ixi + bank] = 1.0        # x_i (+ the error)
        self._M = np.vstack([X, -(self._K @ S), F])
        # the servo form (docs/control.md): u = u*(k) - K_t (x_t - x_t*(k)) - K_i x_i,
        # i.e. the paper's -K x_s plus c(k) = u*(k) + K_t x_t*(k), x_t* the plant states on
        # the reference, the decision histories the feedforward's own, the modulators' 0
        self.ff = None
        if gains.tracking == "servo":
            from ddhcd_rt.control.feedforward import FeedForward

            self.ff = FeedForward(gains.feedforward, self.ref, self._nm, self.p_rod_ref,
                                  self.ts, self.rod_reference)
            self._ccache: dict[int, np.ndarray] = {}
            self._Kt = self._K[:, :n_t].copy()
        self._io = n_p + 2                                     # w(k+1) in M's output
        self._bq = (gains.Bp[:, 0] * gains.taps_p[0], gains.Bp[:, 1] * gains.taps_r[0])
        # the compiled law's ring of per-sample values (r, c0 + b0, c1 + b1, p_r*) by k
        self._kt = np.full(RING, -1, dtype=np.int64)
        self._kv = np.zeros((RING, 4))
        self._build_core()

    def _build_core(self) -> None:
        """The compiled law's object for the loaded gain set, on this controller's ring."""
        self._cc = None
        if self._lawcore is not None:
            self._cc = self._lawcore.Core(
                np.ascontiguousarray(self._M), self._kt, self._kv, self._n_p, self._io,
                self._iy, self._iv, self._ixi, self._iub, self._nm[0], self._nm[1],
                self._nm[3], self.ff is not None)

    def __getstate__(self) -> dict:
        """A copy (``copy.deepcopy``, pickle) leaves the compiled law's module and object
        out: ``__setstate__`` builds its own on the copy's ring."""
        state = self.__dict__.copy()
        state["_lawcore"] = state["_cc"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.law == "compiled":
            self._lawcore = _LAWCORE
            self._build_core()

    def isolate(self, bank: int, chamber: int, on: bool = True) -> None:
        """Never ask ``chamber`` of ``bank`` to stroke again (``on``), or again (not
        ``on``). A decision that falls on its slot idles and the modulator's integrator
        keeps it, so it goes to the next healthy chamber's slot; the fraction limit is the
        healthy share of the bank (the mean flow of the rest at full duty)."""
        iso = self.isolated[bank]
        (iso.add if on else iso.discard)(chamber)
        self.probe_until[bank].pop(chamber, None)
        self.limit[bank] = (self.n - len(iso)) / self.n

    def probe(self, bank: int, chamber: int, until_sample: int) -> None:
        """Let an isolated chamber stroke where the modulator puts a decision on its slot
        up to ``until_sample``: a probe of whether it has recovered (a function of the
        sample, so a plan and the step agree)."""
        if chamber in self.isolated[bank]:
            self.probe_until[bank][chamber] = until_sample

    def _blocked(self, bank: int, k: int, mode: int) -> bool:
        """Whether the decision ``mode`` for sample k falls on an isolated chamber."""
        c = decision_chamber(k, self.n, mode)
        if c not in self.isolated[bank]:
            return False
        return k > self.probe_until[bank].get(c, -1)

    # -- the augmented state as one vector (design model layout, Eq. 31) -------------------
    @property
    def xs(self) -> np.ndarray:
        """x_s = [x_p | ubar_p(k-1..k-p) | ubar_r(k-1..k-p) | v_p, v_r | x_i] (full), or
        [x_p | x_i] (reduced), normalised, at the present estimate: a copy."""
        w = self.w
        parts = [self.xp]
        if self.full:
            parts += [w[self._ihp], w[self._ihr], w[self._iv:self._iv + 2]]
        return np.concatenate(parts + [w[self._ixi:self._ixi + 2]])

    @property
    def x_hat(self) -> np.ndarray:
        """The plant estimate x_p(k|k), normalised."""
        return self.xp

    @property
    def x_prior(self) -> np.ndarray | None:
        """x_p(k+1|k), normalised (None before the first step or after a refusal)."""
        return None if not self._started else self.w[:self._n_p]

    @property
    def ub(self) -> tuple[int, int]:
        """ubar(k+1), the decisions of the last step (piston, rod)."""
        return int(self.w[self._iub]), int(self.w[self._iub + 1])

    @property
    def v(self) -> tuple[float, float]:
        """The modulators' integrators v(k+1) (piston, rod)."""
        return float(self.w[self._iv]), float(self.w[self._iv + 1])

    def adopt(self, gains: GainSet) -> tuple[np.ndarray, np.ndarray]:
        """Swap to ``gains`` between two steps, bumpless; return (u_old, u_new) at the
        present state (equal to round-off).

        The estimate, decision history and modulators stay (same model: the gain set has
        passed ``check_model``). To the paper's law, its integral states are solved again
        so that it gives the old law's fractions at the present state (``_integral_for``,
        as for a start); to the servo form, its integral states are kept (from the paper's:
        zeroed) and a decaying bias carries the difference (``_bump_from``). A controller
        that has not stepped yet simply starts with ``gains``.
        """
        g = self.g
        if (gains.kind, gains.n_p, gains.p, gains.n_states) != (g.kind, g.n_p, g.p,
                                                                g.n_states):
            raise ValueError("adopt: the new gain set has another state layout")
        if not np.allclose(gains.norm, g.norm):
            raise ValueError("adopt: the new gain set has another normalisation")
        if not self._started:
            self._load(gains)
            self.reset()
            return np.zeros(2), np.zeros(2)
        k = self.k + 1
        u_old = self._law_at(k) + np.array(self._bump_at(k))
        was_servo = self.ff is not None
        self._load(gains)
        if self.ff is None:   # the paper's law: its integral states take the difference
            self.w[self._ixi:self._ixi + 2] = self._integral_for(u_old)
            return u_old, self._law_at(k)
        if not was_servo:     # from the paper's law: its integrals held the operating point
            self.w[self._ixi:self._ixi + 2] = 0.0
        self._bump_from(k, u_old)
        return u_old, self._law_at(k) + np.array(self._bump_at(k))

    # -- state ------------------------------------------------------------------------
    def reset(self, sample: Sample | None = None) -> None:
        """Start from rest at ``sample`` (or zeros): estimate = measurement, no history."""
        g = self.g
        self.w = np.zeros(self._iub + 2)   # histories, v, ubar: idle, zero
        self.xp = np.zeros(g.n_p)          # x_p(k|k), normalised
        self.u = [0.0, 0.0]
        self.r = 0.0                       # the position reference of the last step (m)
        self._started = False
        self.k = -1                        # the sample of the last step
        self.hist0 = (IDLE, IDLE)          # ubar latched at that sample, as assumed
        self._bump = (0, 0.0, 0.0, BUMP_SAMPLES)   # the servo form's decaying start bias
        if self._cc is not None:
            self._kt.fill(-1)
        if sample is not None:
            x = [sample.pressure_piston_pa, sample.pressure_rod_pa, 0.0, sample.position_m]
            # at rest the accumulators sit at their line pressures
            x += [sample.pressure_piston_pa, sample.pressure_rod_pa][: g.n_p - 4]
            self.xp = np.array(x) / self._norm
            self.w[:g.n_p] = self.xp
            self._started = True
            # the paper's law: the integral states carry the operating point, solved so
            # that the start is bumpless (u = 0); the servo form's carry only what the
            # model leaves out, so they start at zero and a decaying bias makes the start
            # bumpless instead (``_bump_from``)
            if self.ff is None:
                self.w[self._ixi:self._ixi + 2] = self._integral_for(np.zeros(2))
            else:
                self._bump_from(sample.k, np.zeros(2))

    def _law_at(self, k: int) -> np.ndarray:
        """The law's fractions (before saturation, the bump aside) at the present state for
        the step of sample k: -K x_s + c(k)."""
        return -(self._K @ self.xs) + self.offset(k)

    def _bump_from(self, k: int, u_then: np.ndarray) -> None:
        """Servo form: add b(j) = (u_then - u(k)) e^{-(j - k)/N} to the fractions of step j
        >= k, N = BUMP_SAMPLES: the first step gives ``u_then`` (the fractions before a
        start, zero, or the old law's at a switch), and the servo form takes over within a
        few N without its integral states holding the difference."""
        b = u_then - self._law_at(k)
        self._set_bump(k, float(b[0]), float(b[1]), BUMP_SAMPLES)

    def _set_bump(self, k: int, b0: float, b1: float, n: float) -> None:
        """The servo form's bias b(j) = (b0, b1) e^{-(j - k)/n} from the step of sample k."""
        self._bump = (k, b0, b1, n)
        if self._cc is not None:
            self._kt.fill(-1)   # the compiled law's rows carry the bias: computed again

    def _integral_for(self, u: np.ndarray) -> np.ndarray:
        """The paper's law: integral states that make its fractions ``u`` at the present
        state (everything else as is).

        The law is linear in the absolute (normalised) states, so the LQR steers every
        state to zero and the integral states carry the operating point. Solving
        -K_x x_t - K_i x_i = u for x_i starts (u = 0) or switches (u = the old law's)
        the loop without a bump.
        """
        n_t = self._K.shape[1] - 2
        return np.linalg.solve(self._K[:, n_t:], -u - self._K[:, :n_t] @ self.xs[:n_t])

    def _bump_at(self, k: int) -> tuple[float, float]:
        k0, b0, b1, n = self._bump
        if k < k0 or (b0 == 0.0 and b1 == 0.0):
            return 0.0, 0.0
        f = math.exp(-(k - k0) / n) if k - k0 < 40 * n else 0.0
        return b0 * f, b1 * f

    def rod_reference_pa(self, k: int) -> float:
        """The rod pressure's reference at sample k (Pa)."""
        if self.rod_reference is None:
            return self.p_rod_ref
        return self.rod_reference(k * self.ts)[0]

    def offset(self, k: int) -> np.ndarray:
        """c(k) = u*(k) + K_t x_t*(k), what the servo form adds to -K x_s at the step of
        sample k (zeros for the paper's law)."""
        if self.ff is None:
            return np.zeros(2)
        c = self._ccache.get(k)
        if c is not None:  # a function of k alone: a plan or ``prefetch`` computed it
            return c
        if len(self._ccache) > 4096:  # a caller that never prefetches: start again
            self._ccache.clear()
        ff, p = self.ff, self._p
        xt = list(ff.reference_state(k))
        if self.full:
            # the histories hold ubar(k-1) ... ubar(k-p), each the decision of the step
            # before it; the modulator states (Eq. 27) the feedforward of the last step
            hist = [ff.fraction(k - 2 - j) for j in range(p)]
            xt += [h[0] for h in hist] + [h[1] for h in hist]
            xt += [0.0, 0.0]
        u0, u1 = ff.fraction(k)
        kx = self._Kt @ np.array(xt)
        c = np.array([u0 + kx[0], u1 + kx[1]])
        self._ccache[k] = c
        return c

    # -- the law ----------------------------------------------------------------------
    def step(self, s: Sample, x_true: np.ndarray | None = None) -> Decisions:
        """Decisions for sample s.k + 1 from the measurement of sample s.k.

        ``x_true`` (normalised plant state) replaces the estimate: the paper's full-state
        case, for offline comparison only.
        """
        if not self._started:
            self.reset(s)
        if x_true is not None:  # the estimate replaced: prior and measurement the true state
            nm = self._nm
            self.w[:self._n_p] = x_true
            s = Sample(s.k, x_true[0] * nm[0], x_true[1] * nm[1], x_true[3] * nm[3])
        got = self._core(s.k, s.pressure_piston_pa, s.pressure_rod_pa, s.position_m)
        if got is None:
            return self._refuse(s, "non_finite")
        ub0, ub1, u0, u1 = got
        k1 = s.k + 1
        return Decisions(k1, decision_chamber(k1, self.n, ub0), ub0,
                         decision_chamber(k1, self.n, ub1), ub1, u0, u1)

    def track(self, s: Sample | None = None) -> bool:
        """A sample while the drive holds (every chamber idle): the law's estimate follows
        the measurement of sample s.k (or, with None, of the sample after the last step
        as the model predicts it: a sample given up), the integral action and the
        modulators keep their values, and the decision for s.k + 1 is idle, as the rig
        applies it. After a hold tracked sample by sample the law resumes where it is,
        without ``reset`` (docs/control.md, "Re-entry"). False, and nothing changed, for
        a law not started or a value it refuses."""
        if not self._started:
            return False
        if s is None:
            s = self.predicted_sample()
        got = self._core(s.k, s.pressure_piston_pa, s.pressure_rod_pa, s.position_m,
                         hold=True)
        if got is None:
            self.faults += 1
            return False
        return True

    def resume(self, s: Sample) -> bool:
        """Re-entry at sample s.k after a hold the law tracked (``track`` on every sample
        up to s.k - 1): the estimate, the integral states and the modulators stay as they
        are, and a bias decaying with ``RESUME_BUMP_SAMPLES`` from s.k on makes the step
        of s ask for no displacement, as a start does. False, and nothing changed, where that
        state is not one to go on from: the law did not track up to s.k - 1, a value of s
        is not finite, or the paper's law (its integral states carry the operating point:
        the caller ``reset``s)."""
        if not self._started or self.k != s.k - 1 or self.ff is None:
            return False
        y = (s.pressure_piston_pa, s.pressure_rod_pa, s.position_m)
        if not all(math.isfinite(v) for v in y):
            return False
        w, nm, iy, n_p = self.w.copy(), self._nm, self._iy, self._n_p
        w[iy], w[iy + 1], w[iy + 2] = y[0] / nm[0], y[1] / nm[1], y[2] / nm[3]
        out = self._M[n_p:n_p + 2] @ w    # -K x_s(k|k), as the step computes it
        c = self.offset(s.k)
        self._set_bump(s.k, -(float(out[0]) + float(c[0])), -(float(out[1]) + float(c[1])),
                       RESUME_BUMP_SAMPLES)
        return True

    def _core(self, k: int, p_pa: float, pr_pa: float, x_m: float, hold: bool = False
              ) -> tuple[int, int, float, float] | None:
        """One step of the law on the measurement of sample k: (ubar(k+1) per bank, u(k)
        per bank), or None for a non-finite value (nothing changed then). ``hold``: the
        drive holds (``track``): the estimate steps, the integral action and the
        modulators keep their values, ubar(k+1) is idle and u(k) zero."""
        if self._cc is not None:
            return self._core_compiled(k, p_pa, pr_pa, x_m, hold)
        r = self.ref(k * self.ts)
        isfinite = math.isfinite
        if not (isfinite(p_pa) and isfinite(pr_pa) and isfinite(x_m) and isfinite(r)):
            return None
        nm, w, iy = self._nm, self.w, self._iy
        w[iy] = p_pa / nm[0]
        w[iy + 1] = pr_pa / nm[1]
        w[iy + 2] = x_m / nm[3]
        out = self._M @ w     # [x_p(k|k) | -K x_s | w(k+1), linear part]
        n_p = self._n_p
        r0, r1 = float(out[n_p]), float(out[n_p + 1])
        if self.ff is not None:
            c = self.offset(k)
            b0, b1 = self._bump_at(k)
            r0 += float(c[0]) + b0
            r1 += float(c[1]) + b1
        if not (isfinite(r0) and isfinite(r1)):
            return None
        m0, m1 = self.limit
        u0 = m0 if r0 > m0 else (-m0 if r0 < -m0 else r0)
        u1 = m1 if r1 > m1 else (-m1 if r1 < -m1 else r1)
        wn = out[self._io:]
        iv, ixi, iub = self._iv, self._ixi, self._iub
        if hold:
            u0 = u1 = 0.0
            ub0 = ub1 = IDLE   # u(k) = 0 into the modulators; the integrators as they were
        # integral action, with anti-windup: frozen while a fraction saturates
        elif u0 != r0 or u1 != r1:
            self.saturated += 1
        else:
            wn[ixi] += r / nm[3] - float(out[3])
            wn[ixi + 1] += self.rod_reference_pa(k) / nm[1] - float(out[1])
        # the modulators (DeltaSigma): v(k+1) = v(k) + u(k) - ubar(k), ubar(k+1) = Q(v)
        v0 = float(wn[iv]) + u0
        v1 = float(wn[iv + 1]) + u1
        if not hold:
            ub0 = PUMP if v0 >= 0.5 else (MOTOR if v0 <= -0.5 else IDLE)
            ub1 = PUMP if v1 >= 0.5 else (MOTOR if v1 <= -0.5 else IDLE)
        if self.isolated[0] or self.isolated[1]:
            # a decision on an isolated chamber's slot idles; v keeps it for the next slot
            if ub0 != IDLE and self._blocked(0, k + 1, ub0):
                ub0 = IDLE
                self.skipped += 1
            if ub1 != IDLE and self._blocked(1, k + 1, ub1):
                ub1 = IDLE
                self.skipped += 1
        wn[iv], wn[iv + 1] = v0, v1
        wn[iub], wn[iub + 1] = ub0, ub1
        self.hist0 = (int(w[iub]), int(w[iub + 1]))  # what this controller assumes latched at k
        self.xp = out[:n_p]
        self.w = wn
        self.u = [u0, u1]
        self.r = r
        self.k = k
        return ub0, ub1, u0, u1

    def _row(self, k: int) -> None:
        """The compiled law's row of sample k: what its step needs that depends on k
        alone (the reference, the offset with the start bias, the rod's reference)."""
        if self.ff is not None:
            c = self.offset(k)
            b0, b1 = self._bump_at(k)
            c0, c1 = float(c[0]) + b0, float(c[1]) + b1
        else:
            c0 = c1 = 0.0
        i = k % RING
        self._kv[i] = (self.ref(k * self.ts), c0, c1, self.rod_reference_pa(k))
        self._kt[i] = k

    def _core_compiled(self, k: int, p_pa: float, pr_pa: float, x_m: float,
                       hold: bool = False) -> tuple[int, int, float, float] | None:
        """``_core`` by the compiled law (the same arithmetic; ``_lawcore.c``)."""
        xp = self.xp   # written in place (a plan of the Python path keeps a copy)
        m0, m1 = self.limit
        while True:
            got = self._cc.step(self.w, xp, k, p_pa, pr_pa, x_m, m0, m1, hold)
            if got is None or type(got) is tuple:
                break
            self._row(got)   # a row not computed ahead: now
        if got is None:
            return None
        ub0, ub1, u0, u1, sat, h0, h1, r = got
        self.saturated += sat
        if self.isolated[0] or self.isolated[1]:
            ub0, ub1 = self._skip_isolated(k, ub0, ub1)
        self.hist0 = (h0, h1)
        self.u = [u0, u1]
        self.r = r
        self.k = k
        return ub0, ub1, u0, u1

    def _skip_isolated(self, k: int, ub0: int, ub1: int) -> tuple[int, int]:
        """The compiled step's decisions for sample k + 1 with an isolated chamber's slot
        idled (the decision in w too); v keeps it for the next slot."""
        w, iub = self.w, self._iub
        if ub0 != IDLE and self._blocked(0, k + 1, ub0):
            ub0 = IDLE
            w[iub] = IDLE
            self.skipped += 1
        if ub1 != IDLE and self._blocked(1, k + 1, ub1):
            ub1 = IDLE
            w[iub + 1] = IDLE
            self.skipped += 1
        return ub0, ub1

    def prefetch(self, k_until: int) -> None:
        """Off the critical path (after the command is out): what the steps up to the one
        of sample ``k_until`` need that depends on k alone, the servo form's offsets
        c(k), so that the next plan finds them computed (one new offset per sample, half
        the plan's time when the plan computes it: docs/protocol.md); the ones before the
        present sample are dropped. Nothing else changes: ``offset`` is a function of
        k."""
        if self._cc is not None and self._started:
            kt = self._kt
            for j in range(self.k + 1, k_until + 1):
                if kt[j % RING] != j:
                    self._row(j)
            return
        if self.ff is None or not self._started:
            return
        cache = self._ccache
        if len(cache) > 64:
            for q in [q for q in cache if q < self.k]:
                del cache[q]
        for j in range(self.k + 1, k_until + 1):
            if j not in cache:
                self.offset(j)

    # -- plans and what was applied ---------------------------------------------------------
    def predicted_sample(self) -> Sample:
        """The measurement of sample k + 1 the model predicts after ``step`` of sample k
        (SI units, from the prior estimate)."""
        w, nm = self.w, self._nm
        return Sample(self.k + 1, float(w[0]) * nm[0], float(w[1]) * nm[1],
                      float(w[3]) * nm[3])

    def plan(self, horizon: int) -> list[tuple[int, int]]:
        """After ``step`` of sample k: the decisions (piston, rod) for samples k + 2 ...
        k + horizon that the controller itself would make if every measurement from k + 1
        on came out as its model predicts: the prior estimate run forward, the LQR law,
        the modulators and integral states stepped, exactly as ``step`` does (the same
        step, on ``predicted_sample``). The controller's state is left as it was. Sent
        with the command, the rig falls back to it when a command comes late."""
        if horizon <= 1 or not self._started:
            return []
        if self._cc is not None and not (self.isolated[0] or self.isolated[1]):
            m0, m1 = self.limit
            while True:
                got = self._cc.plan(self.w, self.k, horizon - 1, m0, m1)
                if type(got) is list:
                    return got
                self._row(got)
        snap = (self.w.copy(), self.xp.copy(), self.u, self.r, self.saturated, self.k,
                self.hist0,
                self.skipped)
        out = []
        core, nm0, nm1, nm3 = self._core, self._nm[0], self._nm[1], self._nm[3]
        try:
            for _ in range(horizon - 1):
                w = self.w
                got = core(self.k + 1, float(w[0]) * nm0, float(w[1]) * nm1,
                           float(w[3]) * nm3)
                if got is None:
                    break  # no plan past a value the law refuses
                out.append((got[0], got[1]))
        finally:
            (self.w, self.xp, self.u, self.r, self.saturated, self.k, self.hist0,
             self.skipped) = snap
        return out

    def applied(self, k: int, modes: tuple[int, int]) -> None:
        """What the rig applied at sample k (it says so in its frames of k + 1), before
        ``step`` of sample k + 1. Where it differs from what this controller assumed (a
        plan entry, or idle: the rig had no fresh command in time), the decision history,
        the prediction of sample k + 1 and the modulators follow what was applied: a
        planned or idled sample leaves neither the estimate nor the modulator wrong."""
        if not self._started or k != self.k or modes == self.hist0:
            return  # not the sample this controller last decided on, or as assumed
        dp, dr = modes[0] - self.hist0[0], modes[1] - self.hist0[1]
        # the flow of [k, k+1] enters through tap 0 (Eq. 24); the prediction is linear in it
        w = self.w
        w[:self._n_p] += self._bq[0] * dp + self._bq[1] * dr
        if self._p:
            w[self._ihp.start], w[self._ihr.start] = modes
        self.hist0 = modes
        # the modulator's integrator v(k+1) = v(k) + u(k) - ubar(k): with ubar(k) applied
        w[self._iv] -= dp
        w[self._iv + 1] -= dr

    def _refuse(self, s: Sample, why: str) -> Decisions:
        """Idle both banks for sample s.k + 1 instead of deciding on a non-finite value (a
        measurement, the reference, or the law's own output). The state is not advanced;
        the next step starts again from its measurement (``reset``), bumpless."""
        self._started = False
        self.u = [0.0, 0.0]
        self.faults += 1
        k1 = s.k + 1
        ch = motor_slot(k1, self.n)
        return Decisions(k1, ch, IDLE, ch, IDLE, 0.0, 0.0, fault=why)
