"""Chamber health: what each chamber actually delivers, from what the sensors show.

Each sample, each cylinder side's oil balance gives the volume its bank delivered over
the last interval, from the measurements alone (docs/control.md, "Chamber health"):

    dV_p = A_p dx + C_p(x, p_p) dp_p + T_s Q_Ap,   dV_r = -A_r dx + C_r(x, p_r) dp_r + T_s Q_Ar

with C = V / beta(p) the side's oil capacity and Q_A the accumulator line's orifice flow.
The accumulator pressure is its transducer's (the ACCUMULATOR frame, every 5 samples),
carried between frames by the line's own flow into the gas (adiabatic); the estimator's
linearised line is not good enough here (a balance 25 times worse, measured).

What the applied strokes should have delivered is known: a stroke of chamber c decided
for sample j moves mode V_d prof[i] in the interval [j + i, j + i + 1]
(``stroke_profiles``). Per bank an exponentially weighted least-squares fit estimates
theta_c, the fraction of its design volume each chamber delivers (1: healthy, 0: dead);
each complete stroke is also judged alone (the fit's theta_c plus the matched filter of
the residuals over its window). A chamber is declared failed when its own last
``strikes`` strokes were weak, the fit puts it below ``threshold`` of the bank's median
by ``evidence`` standard errors, and no healthy-looking neighbour in time is still
within ``margin`` of it (strokes a sample apart overlap almost wholly; the fit tells them
apart only as the modulator's patterns vary). A failed chamber's fraction is then frozen
and the fit goes on without it.

Plain numpy on a 20 x 20 system per bank; it runs after the command is out (off the
critical path).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.timing import BANK_NAMES, IDLE, MOTOR, PUMP, decision_chamber
from ddhcd_rt.wire.protocol import POSITION_LSB_M, PRESSURE_LSB_PA


@dataclass(frozen=True)
class Failure:
    """A chamber declared failed (or recovered): bank 0 piston, 1 rod; the sample at which
    it was declared and why."""

    bank: int
    index: int
    sample: int
    t_s: float
    reason: str
    strokes: int          # its strokes from the first weak one to the declaration
    recovered: bool = False   # True: a probe stroke brought it back

    def as_dict(self) -> dict[str, object]:
        return {"bank": BANK_NAMES[self.bank], "index": self.index, "sample": self.sample,
                "t_s": round(self.t_s, 4), "reason": self.reason, "strokes": self.strokes}


def stroke_profiles(params: Params) -> tuple[np.ndarray, np.ndarray]:
    """The fraction of V_d a stroke decided for sample k moves between samples k + i and
    k + i + 1, for a pump stroke and for a motor stroke (same length).

    Motor: the design model's FIR (``fir_taps``: TDC to theta_HM from the decision
    angle). Pump: the chamber at phi_m - pi delivers from BDC to the pumping HPV's
    closing just after TDC, a window the design's FIR only approximates (it shifts the
    tail by a sample; the emulator's single strokes agree with this one to 0.02 per
    sample, docs/control.md)."""
    from ddhcd_rt.control.model import fir_taps

    d = params.ddm
    motor = fir_taps(params, params.control.fir_timing)
    ths = d.sample_angle_rad
    a0 = (d.decision_angle_rad - math.pi) % (2 * math.pi)
    lo_w = math.pi
    hi_w = 2 * math.pi + math.radians(params.valves.hpv_pump_closed_deg)
    pump = []
    j = 0
    while a0 + j * ths < hi_w:
        lo, hi = a0 + j * ths, a0 + (j + 1) * ths
        clo, chi = min(max(lo, lo_w), hi_w), min(max(hi, lo_w), hi_w)
        pump.append(0.5 * (math.cos(chi) - math.cos(clo)))
        j += 1
    n = max(len(pump), len(motor))
    return np.pad(np.array(pump), (0, n - len(pump))), np.pad(motor, (0, n - len(motor)))


def _median(values: list[float]) -> float:
    """The median of a short list (1.0 for none: the design's fraction); sorted() on 20
    floats is some 30 times faster than numpy's median."""
    if not values:
        return 1.0
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


class ChamberHealth:
    """``update(k, ...)`` once per sample, with the measurement of sample k and the modes
    applied at sample k; returns the chambers declared failed or recovered at k.

    Per bank an exponentially weighted least-squares fit (``forgetting`` per sample, in
    information form with a weak ``prior`` at 1) learns what each chamber delivers,
    theta_c; the delta-sigma modulator's patterns differ from revolution to revolution,
    so over its memory the fit tells neighbouring chambers apart although their strokes
    overlap. Each complete stroke is judged alone (``_stroke_share``): weak when it
    delivered under ``threshold`` of what the bank's other chambers did in their last
    strokes. A chamber whose own last ``strikes`` strokes were weak is declared failed
    when the fit puts it ``evidence`` standard errors under ``threshold`` of the bank's
    median and no healthy-looking neighbour in time is within ``margin`` of it
    (``_test``, at most one a solve). Its fraction is then frozen and the fit goes on
    without it; a probe stroke that delivers ``recover`` of the median brings it back.

    ``profiles``: (pump, motor) per-sample stroke fractions (``stroke_profiles``).
    """

    def __init__(self, params: Params, profiles: tuple[np.ndarray, np.ndarray], *,
                 threshold: float = 0.5,
                 strikes: int = 2, forgetting: float = 0.99,
                 evidence: float = 3.0, recover: float = 0.8, prior: float = 0.01,
                 acc_gain: float = 0.2, warmup_s: float = 2.0, margin: float = 0.3,
                 batch: int = 10, isolation: float = 3.0, reach: int = 3,
                 window: int = 160, settle: int = 40, company: int = 4,
                 floor: float = 0.01, probes: int = 2) -> None:
        c, a, o, d = params.cylinder, params.accumulator, params.oil, params.ddm
        if not (0.0 < forgetting < 1.0 and strikes >= 1 and evidence > 0.0 and batch >= 2):
            raise ValueError("health: forgetting in (0, 1), strikes >= 1, evidence > 0, "
                             "batch >= 2")
        self.n = n = d.chambers_per_bank
        self.ts = d.sample_period_s
        pump, motor = (np.asarray(x, dtype=float) for x in profiles)
        self.L = len(pump)
        # by mode: PUMP (1) and MOTOR (-1) index their own profile (floats: per sample)
        self._prof_list = {PUMP: pump.tolist(), MOTOR: motor.tolist()}
        self.vd = (d.displacement_piston_bank_m3, d.displacement_rod_bank_m3)
        self.area = (c.area_piston_m2, c.area_rod_m2)
        self.dead = (c.dead_volume_piston_m3, c.dead_volume_rod_m3)
        self.beta = (c.bulk_modulus_max_pa, o.air_fraction, o.air_reference_pressure_pa,
                     o.air_polytropic_exponent)
        self.patm = o.atmospheric_pressure_pa
        self.kv = a.line_coefficient_m3_per_s_sqrt_pa
        self.dpl2 = d.laminar_pressure_pa ** 2
        self.acc = ((a.volume_piston_m3, a.precharge_piston_pa),
                    (a.volume_rod_m3, a.precharge_rod_pa))
        self.kappa = a.gas_exponent
        # the readings' variances as the controller receives them (the config's sensor
        # figures and the wire's resolution: a uniform step^2 / 12)
        s = params.sensors
        self.var_p = s.pressure_noise_pa ** 2 + PRESSURE_LSB_PA ** 2 / 12
        self.var_x = (s.position_noise_m ** 2 + s.position_resolution_m ** 2 / 12
                      + POSITION_LSB_M ** 2 / 12)
        self.floor2 = ((floor * self.vd[0]) ** 2, (floor * self.vd[1]) ** 2)
        self.p_acc: list[float] | None = None   # the accumulators' pressures (Pa, gauge)
        self.acc_gain = acc_gain
        self.threshold, self.strikes_needed, self.recover = threshold, strikes, recover
        self.lam, self.h, self.margin = forgetting, evidence, margin
        #: at most this many failed chambers per bank (more is the model's error), and no
        #: judgement while the bank's median fraction is below ``min_median``
        self.max_failed = n // 4
        self.min_median = 0.6
        self.max_spread = 0.3       # interquartile range of the healthy chambers' fractions
        self.max_stroke_se = 0.25   # standard error of one stroke's share, to judge it
        self.iso, self.reach, self.window = isolation, reach, window
        self.settle, self.company, self.probes_needed = settle, company, probes
        self.tested = 4   # candidates the change test takes per solve, at most
        self.unfit = [0, 0]   # tests skipped because the bank's median was that low
        self.warmup = round(warmup_s / self.ts)
        # the first sample it saw: the warm-up counts from there (a controller started
        # against a rig whose sample clock has long run sees large sample numbers)
        self.k_first: int | None = None
        # per bank: the mean standard error of one stroke's share, as the strokes come
        # (over 0.25: the bank's strokes are not seen well enough to judge; ``seen``)
        self.stroke_se = np.full(2, math.nan)
        # no bias term: at full duty a dead chamber's deficit has a mean that a bias would
        # take at once, and what it left would point at the wrong chamber; a common model
        # error moves every chamber's fraction alike and the test is against their median
        self.theta = np.ones((2, n))
        # the fit in information form: R = sum lam^age phi phi^T, r = sum lam^age phi y
        self.R = np.zeros((2, n, n))
        self.r = np.zeros((2, n))
        self._eps = np.eye(n) * prior
        self._eps_prior = np.ones(n) * prior
        self._th = [self.theta[0].tolist(), self.theta[1].tolist()]  # as floats
        #: the fit's matrices are updated once per this many samples (the banks in turn)
        self.batch = batch
        # (sample, row {chamber: phi}, y, weight) per sample since the last batch
        self._rows: tuple[list, list] = ([], [])
        self._judged = [False, False]   # strokes judged since the last solve
        # the sample from which each bank's batch is due (the banks half a batch apart);
        # a caller short of time defers it (``update(defer=True)``) to a later sample
        self._due = [batch, batch + batch // 2]
        self._defer = False
        self._quiet_until = -1   # after a gap in the samples: no fit, no judgement before
        self._ref = [1.0, 1.0]          # the bank's median fraction, as of the last solve
        self._now = [1.0, 1.0]          # the median of the last strokes' shares, likewise
        # the residual's variance per sample over what the sensors' noise gives it, per
        # bank (1: the balance is as good as its sensors; the model's error adds)
        self.var = np.ones(2)
        self.var_gain = 1.0 / 500
        # the strokes whose delivery is under way: (sample decided, chamber, mode)
        self.strokes: tuple[deque, deque] = (deque(), deque())
        self.resid: tuple[deque, deque] = (deque(maxlen=self.L + batch + 2),
                                           deque(maxlen=self.L + batch + 2))
        # the change test's window, a batch at a time: (samples, Phi, y, weights); and
        # the fit's theta as of each solve, (sample, theta)
        self._win: tuple[deque, deque] = (deque(maxlen=window // batch + 1),
                                          deque(maxlen=window // batch + 1))
        self._snaps: tuple[deque, deque] = (deque(maxlen=3 * window // batch),
                                            deque(maxlen=3 * window // batch))
        # per bank: the samples strokes were decided at lately, the last change of mode
        self._recent: tuple[deque, deque] = (deque(maxlen=64), deque(maxlen=64))
        self._mode = [IDLE, IDLE]
        self._changed = [-(10 ** 9), -(10 ** 9)]
        self.failed = np.zeros((2, n), dtype=bool)
        self.weak = np.zeros((2, n), dtype=int)      # weak strokes in a row, per chamber
        # the decision of its first weak stroke after two sound ones in a row, and its
        # sound strokes in a row
        self.weak_since = np.full((2, n), -1)
        self.sound = np.full((2, n), 2)
        self.good = np.zeros((2, n), dtype=int)      # a failed one's good probes in a row
        self.last_z = np.ones((2, n))                # the last stroke's delivered share
        self.count = np.zeros((2, n), dtype=int)   # strokes completed, per chamber
        # the samples each chamber was decided to stroke at, the last 1024 (reports)
        self.decided = [[deque(maxlen=1024) for _ in range(n)] for _ in (0, 1)]
        self.events: list[Failure] = []
        self._last: tuple[float, float, float] | None = None
        self.k = -1

    # -- the oil balance --------------------------------------------------------------
    def _capacity(self, bank: int, x: float, p: float) -> float:
        """The cylinder side's oil capacity dV/dp (m^3/Pa) at position x and pressure p."""
        vol = self.dead[bank] + (self.area[0] * x if bank == 0 else -self.area[1] * x)
        bf, eps, p0, kap = self.beta
        pa = max(p + self.patm, 1e3)
        # core.physics.bulk_modulus, in floats (numpy's scalars cost ten times as much)
        e = math.exp((p0 - pa) / bf)
        rr = p0 / pa
        beta = (((1.0 - eps) * e + eps * rr ** (1.0 / kap))
                / ((1.0 - eps) / bf * e + eps / (kap * p0) * rr ** ((kap + 1.0) / kap)))
        return max(vol, 1e-6) / beta

    def _gas_capacity(self, b: int, p: float) -> float:
        """dV_oil/dp (m^3/Pa) of accumulator b at gauge pressure p (0 while empty)."""
        v, pre = self.acc[b]
        if p <= pre:
            return 0.0
        pa, p0a = p + self.patm, pre + self.patm
        return v * (p0a / pa) ** (1.0 / self.kappa) / (self.kappa * pa)

    def delivered(self, x0: float, p0: tuple[float, float], x1: float,
                  p1: tuple[float, float]) -> tuple[tuple[float, float], tuple[float, float]]:
        """Volume (m^3) each bank delivered into its side between two samples, and the
        variance (m^6) the sensors' noise gives it; carries the accumulator pressures
        over the interval.

        The variance: the position's noise through the area, the pressure's through the
        side's capacity and through the line's orifice law at the line's drop (the
        steep one: a stroke whose oil goes into the accumulator across a drop within the
        transducers' noise is all but unseen; one that moves the piston is seen to a
        micrometre), and ``floor_m3`` of the model's own error."""
        dx = x1 - x0
        out = []
        var = []
        pacc = self.p_acc
        assert pacc is not None
        vx, vp = self.var_x, self.var_p
        for b in (0, 1):
            pm = 0.5 * (p0[b] + p1[b])
            geo = self.area[0] * dx if b == 0 else -self.area[1] * dx
            cap = self._capacity(b, 0.5 * (x0 + x1), pm)
            comp = cap * (p1[b] - p0[b])
            dp = pm - pacc[b]
            q = self.kv * dp / math.sqrt(math.sqrt(dp * dp + self.dpl2))   # orifice_flow
            # the law's variance with the drop's noise s^2 (the mean of two readings):
            # Kv^2 s^2 / (4 |dp|) far from zero (its slope), 0.8 Kv^2 s at zero (the
            # square-root law of the noise alone); between, the two joined
            s2 = 0.5 * vp
            var_q = (self.kv * self.kv * s2
                     / (4.0 * math.sqrt(dp * dp + 0.0977 * s2 + self.dpl2)))
            c = self._gas_capacity(b, pacc[b])
            if c > 0.0:
                pacc[b] += self.ts * q / c
            elif q > 0.0:   # an empty accumulator takes oil once the line is above it
                pacc[b] = min(pm, self.acc[b][1] + 1.0)
            else:
                q = 0.0     # ... and gives none
            out.append(geo + comp + self.ts * q)
            var.append(2.0 * vx * self.area[b] ** 2 + 2.0 * vp * cap * cap
                       + self.ts * self.ts * var_q + self.floor2[b])
        return (out[0], out[1]), (var[0], var[1])

    # -- per sample ---------------------------------------------------------------------
    def update(self, k: int, p_piston: float, p_rod: float, x: float,
               applied: tuple[int, int], p_acc: tuple[float, float] | None = None,
               defer: bool = False) -> list[Failure]:
        """The measurement of sample k (SI, gauge), the modes applied at sample k (piston,
        rod: PUMP, IDLE or MOTOR), and the accumulator pressures when a reading of them
        came with this sample (else they are carried). ``defer``: leave the batch (the
        matrices, some 100-300 us) to a later sample; the per-sample part is tens of us."""
        self._defer = defer
        if self.k_first is None:
            self.k_first = k
        events: list[Failure] = []
        last = self._last
        self._last = (x, p_piston, p_rod)
        if self.p_acc is None:
            self.p_acc = [p_piston, p_rod]    # at rest the accumulators sit at the lines
        if p_acc is not None and all(map(math.isfinite, p_acc)):
            # a reading corrects the carried pressure by a share: its noise, through the
            # steep orifice law at a small line drop, would dominate the balance
            a = self.acc_gain
            for b in (0, 1):
                self.p_acc[b] += a * (float(p_acc[b]) - self.p_acc[b])
        if last is not None and k == self.k + 1 and all(map(math.isfinite, self._last)):
            y, vy = self.delivered(last[0], (last[1], last[2]), x, (p_piston, p_rod))
            for b in (0, 1):
                events += self._fit(b, k, y[b] / self.vd[b], self.vd[b] ** 2 / vy[b])
        elif last is not None and k != self.k + 1:
            for q in self.strokes:   # a gap: what was under way cannot be attributed
                q.clear()
            # nor what the strokes decided in the gap deliver after it: no sample enters
            # the fit, and no stroke decided before then is judged, for a stroke's length
            self._quiet_until = k + self.L

        self.k = k
        for b in (0, 1):
            if applied[b] != IDLE:
                if applied[b] != self._mode[b]:
                    self._mode[b], self._changed[b] = applied[b], k
                self._recent[b].append(k)
                c = decision_chamber(k, self.n, applied[b])
                self.strokes[b].append((k, c, applied[b]))
                self.decided[b][c].append(k)
        self.events += events
        return events

    def _fit(self, b: int, k: int, y: float, w: float) -> list[Failure]:
        """Bank b's interval [k-1, k] (y in units of V_d, w the inverse of its noise
        variance in V_d^2): what the strokes under way should have delivered, the
        residual against the fit, kept for the batch. Plain floats: this runs every
        sample; the matrices once per ``batch`` samples."""
        q, L, prof = self.strokes[b], self.L, self._prof_list
        th = self._th[b]
        row: dict[int, float] = {}
        pred = 0.0
        for j, c, mode in q:
            i = k - 1 - j
            if 0 <= i < L:
                v = mode * prof[mode][i]
                row[c] = row.get(c, 0.0) + v
                pred += v * th[c]
        res = y - pred
        self.resid[b].append((k, res, w))
        events: list[Failure] = []
        quiet = self._quiet_until
        while q and k - 1 - q[0][0] >= L - 1:   # delivered all it will: judged now
            stroke = q.popleft()
            if stroke[0] >= quiet:
                events += self._judge(b, *stroke, k)
        if k < quiet:
            return events   # strokes of a gap still deliver: nothing to learn from this
        v = self.var[b]
        self.var[b] = v + self.var_gain * (min(w * res * res, 25.0 * v) - v)
        self._rows[b].append((k, row, y, w))
        if k >= self._due[b] and not self._defer:
            self._due[b] = k + self.batch
            events += self._batch_fit(b, k)
        return events

    def _judge(self, b: int, j: int, c: int, mode: int, k: int) -> list[Failure]:
        """One complete stroke of chamber c (decided at sample j): weak or not, against
        what the bank's other chambers delivered in their last strokes (``_now``, as of
        the last batch): a moment when the balance misses for every chamber alike (an
        accumulator that is not the model's emptying) weakens none of them. A failed
        chamber's stroke is a probe."""
        self.count[b, c] += 1
        # not judged: a stroke within ``settle`` samples of the bank's change of mode
        # (its first strokes each way read low alike), one with fewer than ``company``
        # other strokes of its bank around it (the balance's error, a share of the
        # bank's flow, is then all its own), one the sensors see too poorly
        company = sum(1 for jj in self._recent[b] if j - self.L <= jj <= j + self.L) - 1
        if j - self._changed[b] < self.settle or company < self.company:
            return []
        z, se = self._stroke_share(b, j, c, mode)
        if math.isfinite(se):
            m = self.stroke_se[b]
            self.stroke_se[b] = se if not math.isfinite(m) else m + 0.02 * (se - m)
        if se > self.max_stroke_se:
            return []
        self.last_z[b, c] = z
        now = self._now[b]
        if self.failed[b, c]:
            return self._probe_result(b, c, z / now, k)
        if z < self.threshold * now:
            if self.sound[b, c] >= 2:   # weak after two sound strokes: a change from here
                self.weak_since[b, c] = j
            self.sound[b, c] = 0
            self.weak[b, c] += 1
        else:
            self.sound[b, c] += 1
            self.weak[b, c] = 0
        self._judged[b] = True
        return []

    def _batch_fit(self, b: int, k: int) -> list[Failure]:
        """The batch into the fit (R = lam^m R + the rows' outer products, each weighted
        by its age); if strokes were judged meanwhile, the fit solved and the test."""
        n, rows = self.n, self._rows[b]
        m = len(rows)
        events: list[Failure] = []
        if m:
            Phi = np.zeros((m, n))
            Y = np.empty(m)
            W = np.empty(m)
            K = np.empty(m, dtype=np.int64)
            for i, (kk, row, y, wt) in enumerate(rows):
                for c, v in row.items():
                    Phi[i, c] = v
                Y[i] = y
                W[i] = wt
                K[i] = kk
            rows.clear()
            self._win[b].append((K, Phi.copy(), Y.copy(), W))
            fz = self.failed[b]
            if fz.any():   # a failed chamber's fraction is frozen: its part is known
                Y -= Phi[:, fz] @ self.theta[b, fz]
                Phi[:, fz] = 0.0
            w = self.lam ** np.arange(m - 1, -1, -1.0) * W
            Pw = Phi * w[:, None]
            decay = self.lam ** m
            R, r = self.R[b], self.r[b]
            R *= decay
            R += Pw.T @ Phi
            r *= decay
            r += Pw.T @ Y
        if self._judged[b]:
            self._judged[b] = False
            fz = self.failed[b]
            th = np.linalg.solve(self.R[b] + self._eps, self.r[b] + self._eps_prior)
            th[fz] = self.theta[b, fz]
            self.theta[b] = th
            self._snaps[b].append((k, th.copy()))
            self._ref[b] = self._median_healthy(self.theta[b], b, 0.05)
            if self.k_first is not None and k - self.k_first >= self.warmup:
                events += self._test(b, k)
            self._now[b] = self._median_healthy(self.last_z[b], b, 0.2)
            self._th[b] = self.theta[b].tolist()   # a declaration may have set one
        return events

    def _median_healthy(self, values: np.ndarray, b: int, floor: float) -> float:
        """The median of ``values`` over bank b's healthy chambers, at least ``floor``."""
        return max(_median([v for v, f in zip(values.tolist(), self.failed[b].tolist(),
                                              strict=True) if not f]), floor)

    def _test(self, b: int, k: int) -> list[Failure]:
        """Declare at most one chamber of bank b: among those whose own last ``strikes``
        strokes were weak, the one the fit says delivers least, if the fit puts it below
        ``threshold`` of the median by ``evidence`` of its standard errors."""
        cand = (~self.failed[b]) & (self.weak[b] >= self.strikes_needed)
        if not cand.any() or self.failed[b].sum() >= self.max_failed:
            return []
        th = self.theta[b]
        ref = self._ref[b]    # the bank's median fraction over its healthy chambers
        ok = sorted(v for v, f in zip(th.tolist(), self.failed[b].tolist(), strict=True)
                    if not f)
        spread = ok[(3 * len(ok)) // 4] - ok[len(ok) // 4] if ok else 0.0   # about the IQR
        if ref < self.min_median:
            # the bank's chambers read low alike: the balance does not fit this rig well
            # enough to judge a chamber (a model error, e.g. an accumulator that is not
            # the design's)
            self.unfit[b] += 1
            return []
        events = self._change_test(b, k, cand)
        if events:
            return events
        if spread > self.max_spread:
            # the fit's fractions spread widely: at full duty a deficit smears over the
            # bank (the pattern alternating from chamber to chamber is all but
            # unobservable) and the slow test cannot point at one chamber
            self.unfit[b] += 1
            return []
        se = np.sqrt(self.var[b] * np.diag(np.linalg.inv(self.R[b] + self._eps)))
        cand &= (self.threshold * ref - th) > self.h * se
        if not cand.any():
            return []
        c = int(np.flatnonzero(cand)[np.argmin(th[cand])])
        z = float(th[c]) / ref
        if z >= self.threshold:
            return []
        # not while the fit cannot yet tell it from a neighbour in time (strokes a sample
        # or two apart overlap almost wholly): a healthy-looking neighbour within
        # ``margin`` of it means wait for more strokes
        for dc in (-2, -1, 1, 2):
            o = (c + dc) % self.n
            zo = float(th[o]) / ref
            if not self.failed[b, o] and self.threshold <= zo < z + self.margin:
                return []
        self.failed[b, c] = True
        self.theta[b, c] = max(float(th[c]), 0.0)
        strokes = int(self.weak[b, c])
        sig = (self.threshold * ref - float(th[c])) / float(se[c])
        return [Failure(b, c, k, k * self.ts, f"delivers {z:.2f} of the bank's median "
                        f"({strokes} weak strokes in a row; {sig:.1f} standard errors "
                        "below half)", strokes)]

    def _change_test(self, b: int, k: int, cand: np.ndarray) -> list[Failure]:
        """The fast test: a chamber whose last strokes were weak, against the hypothesis
        that it changed at its first weak stroke (a generalised likelihood ratio).

        Over the samples since then, the residuals against the fit as it stood before
        (failed chambers at their frozen fractions) are regressed on the candidate's
        strokes alone: its new fraction, and how much better that explains them than the
        same change of any neighbour within ``reach`` (whose strokes overlap its own),
        than a change common to the bank's strokes or a constant. Declared when the new
        fraction is ``evidence`` standard errors below ``threshold`` of the median and it
        explains the residuals better than every alternative by ``isolation``^2 (the
        likelihood ratio's log, times two). Some strokes after a fault instead of the slow
        fit's ten or more; the slow test stays for what this one cannot isolate."""
        n, ref = self.n, self._ref[b]
        best: tuple[float, Failure] | None = None
        if not self._win[b]:
            return []
        Ks, Ps, Ys, Ws = (np.concatenate(a) for a in zip(*self._win[b], strict=True))
        Ks, Ps, Ys, Ws = Ks[-self.window:], Ps[-self.window:], Ys[-self.window:], Ws[-self.window:]
        # at most ``tested`` of them (a bound on the time): the longest weak runs, the
        # weakest last stroke first
        order = sorted(np.flatnonzero(cand).tolist(),
                       key=lambda c: (-int(self.weak[b, c]), float(self.last_z[b, c])))
        for c in order[:self.tested]:
            j0 = int(self.weak_since[b, c])
            snap = None
            for ks, th in self._snaps[b]:
                if ks <= j0:
                    snap = th
            if snap is None:
                continue   # the window holds no fit from before its first weak stroke
            sel = Ks > j0
            m = int(sel.sum())
            if m < self.L:
                continue
            Phi, Y, W = Ps[sel], Ys[sel], Ws[sel]
            base = snap.copy()
            fz = self.failed[b]
            base[fz] = self.theta[b, fz]
            r = (Y - Phi @ base) * W
            g = Phi.T @ r
            e = (Phi * Phi).T @ W
            if e[c] <= 0.0:
                continue
            rss = float(r @ (Y - Phi @ base))
            # the noise's scale: the fit's, or this window's if it fits worse
            var = max(float(self.var[b]), (rss - g[c] ** 2 / e[c]) / (m - 1))
            frac = float(base[c] + g[c] / e[c])
            se = math.sqrt(var / e[c])
            sig = (self.threshold * ref - frac) / se
            if sig <= self.h or frac >= self.threshold * ref:
                continue
            gain_c = g[c] ** 2 / e[c]
            alt = 0.0
            for dc in range(-self.reach, self.reach + 1):
                o = (c + dc) % n
                if dc and e[o] > 0.0 and g[o] < 0.0:   # a failed one's, too: off its value
                    alt = max(alt, g[o] ** 2 / e[o])
            every = Phi.sum(axis=1)
            for reg in (every, every - Phi[:, c], np.ones(m)):
                ee = float((reg * reg) @ W)
                if ee > 0.0:
                    alt = max(alt, float(reg @ r) ** 2 / ee)
            gap = (gain_c - alt) / var
            if gap <= self.iso ** 2:
                continue
            z = frac / ref
            strokes = int(self.weak[b, c])
            f = Failure(b, c, k, k * self.ts, f"delivers {z:.2f} of the bank's median "
                        f"({strokes} weak strokes in a row; {sig:.1f} standard errors "
                        f"below half, {math.sqrt(gap):.1f} better than any other "
                        "explanation)", strokes)
            if best is None or gain_c > best[0]:
                best = (gain_c, f, frac)
        if best is None:
            return []
        _, f, frac = best
        self.failed[b, f.index] = True
        self.theta[b, f.index] = max(frac, 0.0)
        return [f]

    def _stroke_share(self, b: int, j: int, c: int, mode: int) -> tuple[float, float]:
        """What one complete stroke of chamber c (decided at sample j) delivered, as a
        share of its bank's median, and its standard error: the chamber's fraction in the
        slow fit plus the weighted matched filter of the residuals over its window (so it
        does not matter how much of a change the slow fit has learnt already)."""
        acc = 0.0
        e = 0.0
        prof = self._prof_list[mode]
        for kk, rr, w in self.resid[b]:
            i = kk - 1 - j
            if 0 <= i < self.L:
                acc += w * rr * prof[i]
                e += w * prof[i] * prof[i]
        if e <= 0.0:
            return 1.0, math.inf
        delivered = float(self.theta[b, c]) + mode * acc / e
        ref = self._ref[b]
        return delivered / ref, math.sqrt(self.var[b] / e) / ref

    def _probe_result(self, b: int, c: int, z: float, k: int) -> list[Failure]:
        """A failed chamber's probe stroke is complete: back in service if it delivered."""
        if z < self.recover:
            self.good[b, c] = 0
            # its frozen fraction follows its probes, a share at a time (one stroke's
            # share is noisy, and the fit takes the rest as known)
            t = float(self.theta[b, c])
            self.theta[b, c] = t + 0.3 * (max(z * self._ref[b], 0.0) - t)
            return []
        self.good[b, c] += 1
        if self.good[b, c] < self.probes_needed:
            return []
        self.failed[b, c] = False
        self.weak[b, c] = self.good[b, c] = 0
        self.theta[b, c] = 1.0
        return [Failure(b, c, k, k * self.ts, f"recovered: {self.probes_needed} probe "
                        f"strokes in a row delivered, the last {z:.2f} of the bank's median",
                        1, recovered=True)]

    def seen(self) -> dict[str, bool]:
        """Per bank: whether its strokes are seen well enough to judge (the mean standard
        error of one stroke's share under ``max_stroke_se``)."""
        return {BANK_NAMES[b]: bool(self.stroke_se[b] <= self.max_stroke_se)
                for b in (0, 1)}

    def fractions(self) -> dict[str, list[float]]:
        """theta per chamber, per bank (the delivered fraction of the design volume)."""
        return {BANK_NAMES[b]: [round(float(v), 3) for v in self.theta[b]] for b in (0, 1)}
