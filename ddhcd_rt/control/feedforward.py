"""The servo law's reference side: the state trajectory that tracks the reference and the
bank flows that drive the model along it (model-inverse feedforward). numpy-free floats
per sample; the real-time process imports this.

Derivation (docs/control.md, "Servo form"): the reference gives x = r, v = r', a = r'',
j = r''' (``Trajectory.jet``), and the rod pressure has its constant reference p_r*.
Newton's law of the design model (Eq. 19, with the optional Coulomb term of Eq. 2)

    M a = A_p p_p - A_r p_r - B_v v - k x - F_c tanh(gamma v)

gives the piston pressure p_p*(t) and its rate; the pressure equations (Eq. 20) with the
accumulator lines of the design model

    V_p/beta dp_p/dt = q_p - A_p v - G (p_p - p_Ap),   C_Ap dp_Ap/dt = G (p_p - p_Ap)
    V_r/beta dp_r/dt = q_r + A_r v - G (p_r - p_Ar),   C_Ar dp_Ar/dt = G (p_r - p_Ar)

give the flows q_p*, q_r* that hold them there; the accumulator pressures p_A* follow
p* through their lines, a first-order lag (time constant C_A/G, 0.3-0.6 s here), which is
integrated exactly per sample: the generator's only state (at a start, the lines
settled: p_A* = p*). A bank's mean flow is its FIR
sum times the displacement fraction, and a fraction decided at sample k flows from k+1
on, spread over the taps: the feedforward fraction of step k is q*(t_k + lead) / sum(taps),
lead = T_s (1.5 + the taps' centroid).

``reference_state(k)`` is x_p*(t_k) in the design model's normalised coordinates,
``fraction(k)`` the feedforward fraction per bank of step k. Both are a function of k
only: the generator runs forward over a ring of samples and gives the same numbers to a
step and to the plan that looked ahead.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from ddhcd_rt.control.gains import FF_KEYS
from ddhcd_rt.control.model import Normalisation, build_model, feedforward_section

RING = 512   # samples the generator keeps (a plan looks ahead H, the histories back p)
BLOCK = 64   # a (re)start begins at a block boundary, one block back (see ``_at``)


class FeedForward:
    """The reference trajectory of the plant states and the feedforward fractions.

    ``ff``: the gain file's ``feedforward`` section (SI, ``FF_KEYS``); ``ref`` a
    :class:`~ddhcd_rt.control.references.Trajectory`; ``norm`` the design model's
    normalisation of the plant states (n_p = 4 or 6); ``p_rod_ref_pa`` the rod pressure's
    reference (Pa), held, or with ``rod_ref`` (t -> (p_r*, dp_r*/dt), Pa and Pa/s) one
    that moves (the identification experiments'); ``ts`` the sample period (s).
    """

    def __init__(self, ff: dict[str, Any], ref: Any, norm: tuple[float, ...],
                 p_rod_ref_pa: float, ts: float,
                 rod_ref: Callable[[float], tuple[float, float]] | None = None) -> None:
        self.ff = {k: float(ff[k]) for k in FF_KEYS}
        self.ref, self.ts, self.pr = ref, ts, p_rod_ref_pa
        self.rod_ref = rod_ref
        self.nm = tuple(float(v) for v in norm)
        self.n_p = len(self.nm)
        f = self.ff
        lead = f["lead_s"] / ts
        self.L = int(math.floor(lead))           # whole samples of the lead
        self.frac = (lead - self.L) * ts          # and the rest, s
        g = f["line_conductance_m3_per_s_pa"]
        self._a = [math.exp(-ts * g / c) if g > 0 and c > 0 else 0.0
                   for c in (f["accumulator_capacity_piston_m3_per_pa"],
                             f["accumulator_capacity_rod_m3_per_pa"])]
        self._x: list[tuple[float, ...] | None] = [None] * RING  # x_p*(t_m), normalised
        self._q: list[tuple[float, float]] = [(0.0, 0.0)] * RING  # q*(t_m + frac), m^3/s
        self._hi = -(1 << 60)                     # the last sample generated
        self._acc = (0.0, 0.0)                    # p_A*(t_hi), Pa

    # -- the physics of one instant ---------------------------------------------------------
    def _rod(self, t: float) -> tuple[float, float]:
        """(p_r*, dp_r*/dt) at t (Pa, Pa/s): held, or the moving reference's."""
        return (self.pr, 0.0) if self.rod_ref is None else self.rod_ref(t)

    def _point(self, t: float) -> tuple[float, float, float, float]:
        """(x, v, p_p*, dp_p*/dt) at t: the reference and Newton's law solved for p_p."""
        f = self.ff
        x, v, a, j = self.ref.jet(t)
        pr, dpr = self._rod(t)
        fc, gam = f["coulomb_n"], f["friction_slope_s_per_m"]
        th = math.tanh(gam * v) if fc else 0.0
        force = (f["mass_kg"] * a + f["viscous_ns_per_m"] * v + f["spring_n_per_m"] * x
                 + fc * th + f["load_force_n"] + f["area_rod_m2"] * pr)
        dforce = (f["mass_kg"] * j + f["viscous_ns_per_m"] * a + f["spring_n_per_m"] * v
                  + (fc * gam * (1.0 - th * th) * a if fc else 0.0)
                  + f["area_rod_m2"] * dpr)
        ap = f["area_piston_m2"]
        return x, v, force / ap, dforce / ap

    def _flows(self, t: float, acc: tuple[float, float]) -> tuple[float, float]:
        """(q_p*, q_r*) at t with the accumulators at ``acc`` (Pa): each side's piston
        flow, the oil its pressure's change compresses, and its line."""
        f = self.ff
        x, v, pp, dpp = self._point(t)
        pr, dpr = self._rod(t)
        beta, g = f["bulk_modulus_pa"], f["line_conductance_m3_per_s_pa"]
        vp = f["dead_volume_piston_m3"] + f["area_piston_m2"] * x
        qp = f["area_piston_m2"] * v + vp / beta * dpp + g * (pp - acc[0])
        qr = -f["area_rod_m2"] * v + g * (pr - acc[1])
        if dpr:   # a held rod pressure compresses no oil
            vr = f["dead_volume_rod_m3"] - f["area_rod_m2"] * x
            qr += vr / beta * dpr
        return qp, qr

    def _gen(self, m: int) -> None:
        """Generate sample m (the one after the last, or a fresh start at m)."""
        t = m * self.ts
        x, v, pp, _ = self._point(t)
        pr = self._rod(t)[0]
        if m != self._hi + 1:   # a start (or a jump): the lines settled, as at rest
            self._acc = (pp, pr)
        acc = self._acc
        nm = self.nm
        state = (pp / nm[0], pr / nm[1], v / nm[2], x / nm[3])
        if self.n_p == 6:
            state += (acc[0] / nm[4], acc[1] / nm[5])
        qp, qr = self._flows(t + self.frac, acc)
        i = m % RING
        self._x[i] = state
        self._q[i] = (qp, qr)
        # the lines to the next sample: exact for p* held over the sample
        a0, a1 = self._a
        self._acc = (pp + (acc[0] - pp) * a0, pr + (acc[1] - pr) * a1)
        self._hi = m

    def _at(self, m: int) -> int:
        """The ring's slot of sample m, generated if it is not kept."""
        hi = self._hi
        if m > hi + RING // 2 or m <= hi - RING // 2:
            # far from what is kept: start again, at a point that depends on m alone (the
            # block boundary one block before it), so that every caller that starts near m
            # (a warm-up step, the first step, an offline run) gets the same numbers
            self._gen(m - m % BLOCK - BLOCK)
        while self._hi < m:
            self._gen(self._hi + 1)
        return m % RING

    # -- what the law asks ------------------------------------------------------------------
    def reference_state(self, k: int) -> tuple[float, ...]:
        """x_p*(t_k): the plant states on the reference, normalised (n_p values)."""
        return self._x[self._at(k)]  # type: ignore[return-value]

    def fraction(self, k: int) -> tuple[float, float]:
        """The feedforward fraction (piston, rod) of step k: the flow of t_k + lead."""
        f = self.ff
        qp, qr = self._q[self._at(k + self.L)]
        return qp / f["flow_per_fraction_piston_m3_s"], qr / f["flow_per_fraction_rod_m3_s"]

    def max_fractions(self, t0: float, t1: float) -> tuple[float, float, float, float]:
        """(max |u*_p|, its time, max |u*_r|, its time) over [t0, t1]: what the reference
        asks of the banks (``fit_reference`` refuses more than 1)."""
        n0, n1 = int(t0 / self.ts), int(t1 / self.ts)
        best = [0.0, t0, 0.0, t0]
        for k in range(n0, n1 + 1):
            up, ur = self.fraction(k)
            if abs(up) > best[0]:
                best[0], best[1] = abs(up), k * self.ts
            if abs(ur) > best[2]:
                best[2], best[3] = abs(ur), k * self.ts
        return best[0], best[1], best[2], best[3]


#: a shaped reference leaves the feedback this much of each bank's flow
SHAPE_MARGIN = 0.9


class Demand:
    """What a reference asks of the banks, for the drive of ``params``: the feedforward
    fraction's peak per bank and when (the inverse of the design model: the flow into the
    cylinder, the oil and the accumulators, the Coulomb term aside). The design model is
    built once; a shaping bisection asks for many references."""

    def __init__(self, params: Any) -> None:
        model = build_model(params)
        # the Coulomb term left out: its pressure swing at a velocity reversal asks a
        # short burst of line flow whatever the reference, which the feedback rides out
        self.section = feedforward_section(params, model, coulomb=False)
        self.norm = tuple(Normalisation.from_params(params).P(model.n_p).diagonal())
        self.pr, self.ts = params.control.rod_pressure_reference_pa, model.ts

    def __call__(self, ref: Any, t_end: float | None = None) -> dict[str, float]:
        """The peaks over ``[0, t_end]`` (default: the reference's ``span_s``)."""
        ff = FeedForward(self.section, ref, self.norm, self.pr, self.ts)
        up, tp, ur, tr = ff.max_fractions(0.0, ref.span_s if t_end is None else t_end)
        return {"piston": up, "piston_at_s": tp, "rod": ur, "rod_at_s": tr}


def demand(params: Any, ref: Any, t_end: float | None = None) -> dict[str, float]:
    """What ``ref`` asks of the banks of the drive of ``params`` (``Demand``)."""
    return Demand(params)(ref, t_end)


def fit_reference(params: Any, ref: Any, shape: bool = False) -> tuple[Any, dict[str, Any]]:
    """``ref`` if the banks can deliver what it asks (each fraction's peak <= 1), else
    with ``shape`` the same reference played slower (by the largest factor whose peak is
    <= SHAPE_MARGIN, found by bisection), else a ConfigError with the limit it breaks."""
    from ddhcd_rt.config.params import ConfigError
    from ddhcd_rt.control.references import time_scaled

    asks = Demand(params)
    d = asks(ref)
    peak = max(d["piston"], d["rod"])
    info: dict[str, Any] = {"demand": d, "time_scale": 1.0}
    if peak <= 1.0:
        return ref, info
    bank = "piston" if d["piston"] >= d["rod"] else "rod"
    if not shape:
        raise ConfigError(
            f"reference {getattr(ref, 'name', '?')!r} asks the {bank} bank for "
            f"{peak:.2f} of its flow at t = {d[bank + '_at_s']:.3f} s (the banks deliver "
            f"1.00, their accumulators included): slow it down, or pass --shape")
    lo, hi = 0.0, 1.0
    for _ in range(24):
        mid = 0.5 * (lo + hi)
        dm = asks(time_scaled(ref, mid))
        lo, hi = (mid, hi) if max(dm["piston"], dm["rod"]) <= SHAPE_MARGIN else (lo, mid)
    shaped = time_scaled(ref, lo)
    info.update(time_scale=lo, shaped_demand=asks(shaped))
    return shaped, info
