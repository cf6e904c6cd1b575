"""The identification experiments' reference: the closed loop led to a few operating
points and, at each, a small multisine of the position reference, so that the recorded
pressures and position carry the plant's response over a band of frequencies at more
than one stiffness (the accumulators' and the cylinder's change with the position and
the pressure) while the law keeps the cylinder inside the limits.

Every segment joins the next with its position, velocity and acceleration continuous
(quintic smoothstep moves, the multisine faded in and out by the same; the jerk steps
there, as at the sine's fade-in), so the servo law's model-inverse feedforward
(``control.feedforward``) gets an analytic ``jet`` throughout."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.references import Jet, Trajectory

#: the multisine's frequencies (Hz): below, around and above the loop's bandwidth
FREQUENCIES_HZ = (0.25, 0.5, 1.0, 2.0, 3.0)
COMPONENT_M = 0.8e-3     # each component's amplitude (m): the sum stays within 4 mm
#: the rod-pressure reference's multisine, at the same time (frequencies between the
#: position's: the two responses tell apart): the law holds the rod side at its
#: reference, so without it the rod side's parameters are barely excited
ROD_FREQUENCIES_HZ = (0.35, 0.7, 1.4, 2.5)
ROD_COMPONENT_PA = 1.5e5  # each component's amplitude (Pa): the sum within 6 bar
#: a move between operating points peaks at this speed (m/s), and lasts at least
#: MOVE_MIN_S: the fit needs motion faster than the multisine's (its viscous friction
#: shows above the Stribeck range) and the banks give it with a margin
MOVE_PEAK_M_S = 0.05
MOVE_MIN_S = 0.4
SETTLE_S = 0.5           # standing before the multisine fades in (s)
RAMP_S = 0.5             # the multisine's fade in and out (s)


def smoothstep(t: float, T: float) -> Jet:
    """The quintic 10 s^3 - 15 s^4 + 6 s^5 of s = t/T, clipped to [0, 1], and its first
    three derivatives in t (1/s, 1/s^2, 1/s^3)."""
    if t <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if t >= T:
        return 1.0, 0.0, 0.0, 0.0
    s = t / T
    return (s ** 3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2 / T,
            60 * s * (1 - s) * (1 - 2 * s) / T ** 2, 60 * (1 - 6 * s + 6 * s * s) / T ** 3)


def _mul(a: Jet, b: Jet) -> Jet:
    """The jet of a product (Leibniz)."""
    return (a[0] * b[0], a[1] * b[0] + a[0] * b[1],
            a[2] * b[0] + 2 * a[1] * b[1] + a[0] * b[2],
            a[3] * b[0] + 3 * a[2] * b[1] + 3 * a[1] * b[2] + a[0] * b[3])


@dataclass(frozen=True)
class Segment:
    """One operating point: the move to it begins at ``t0`` (s) from ``x_from`` (m); its
    multisine runs from ``t_ms`` for ``seconds``."""

    t0: float
    x_from: float
    x: float
    t_ms: float
    seconds: float

    @property
    def t_end(self) -> float:
        return self.t_ms + self.seconds

    @property
    def move_s(self) -> float:
        return move_time(self.x - self.x_from)


def move_time(d: float) -> float:
    """How long a quintic move of ``d`` (m) takes to peak at MOVE_PEAK_M_S (its peak
    speed is 15/8 of its mean), MOVE_MIN_S at least (s)."""
    return max(MOVE_MIN_S, 1.875 * abs(d) / MOVE_PEAK_M_S)


class Excitation(Trajectory):
    """Moves to each of ``points`` (m) in turn, stands, then a multisine of
    ``seconds`` (s) there: the components of ``FREQUENCIES_HZ``, ``COMPONENT_M`` each,
    with Schroeder's phases (a low crest factor), faded in and out over ``RAMP_S``; then
    back to ``x_start`` (a move and ``SETTLE_S`` standing), so that the step leaves the
    cylinder where it found it (the next step's reference starts there)."""

    name = "excitation"

    def __init__(self, x_start: float, points: tuple[float, ...], seconds: float,
                 p_rod_pa: float | None = None) -> None:
        if seconds <= 2 * RAMP_S:
            raise ValueError(f"an operating point's multisine of {seconds:g} s: want more "
                             f"than {2 * RAMP_S:g} s (its fade in and out)")
        segs, t, x = [], 0.0, x_start
        for p in points:
            segs.append(Segment(t, x, p, t + move_time(p - x) + SETTLE_S, seconds))
            t, x = segs[-1].t_end, p
        self.segments = tuple(segs)
        self.x_start = x_start
        k = len(FREQUENCIES_HZ)
        self.components = tuple((COMPONENT_M, 2 * math.pi * f, -math.pi * i * (i - 1) / k)
                                for i, f in enumerate(FREQUENCIES_HZ, start=1))
        kr = len(ROD_FREQUENCIES_HZ)
        self.p_rod = p_rod_pa
        self.rod_components = () if p_rod_pa is None else tuple(
            (ROD_COMPONENT_PA, 2 * math.pi * f, -math.pi * i * (i - 1) / kr)
            for i, f in enumerate(ROD_FREQUENCIES_HZ, start=1))
        reach = COMPONENT_M * k
        self.lo = min(x_start, *points) - reach
        self.hi = max(x_start, *points) + reach
        self.period = None
        self.t_return = t   # the move back to x_start begins here (s)
        self.return_s = move_time(x_start - x)
        self.span_s = t + self.return_s + SETTLE_S

    @property
    def velocity_peak_m_s(self) -> float:
        """A bound on the reference's speed (m/s): a move's peak (15/8 of its mean
        speed), or the multisine's sum of a_k w_k with its fade's share (the fade's
        slope, 15/8 per ramp, times the sum of a_k)."""
        moves = max(abs(d) * 1.875 / move_time(d) for d in
                    [s.x - s.x_from for s in self.segments]
                    + [self.x_start - self.segments[-1].x])
        amp = sum(a for a, _, _ in self.components)
        ms = sum(a * w for a, w, _ in self.components) + 1.875 / RAMP_S * amp
        return max(moves, ms)

    def _multisine(self, t: float, components: tuple[tuple[float, float, float], ...] = ()
                   ) -> Jet:
        r = v = acc = j = 0.0
        for a, w, ph in components or self.components:
            s, c = math.sin(w * t + ph), math.cos(w * t + ph)
            r += a * s
            v += a * w * c
            acc -= a * w * w * s
            j -= a * w ** 3 * c
        return r, v, acc, j

    def jet(self, t: float) -> Jet:
        if t >= self.t_return:   # the move back, then standing at x_start
            h = smoothstep(t - self.t_return, self.return_s)
            x0 = self.segments[-1].x
            d = self.x_start - x0
            return x0 + d * h[0], d * h[1], d * h[2], d * h[3]
        seg = self.segments[-1]
        for s in self.segments:
            if t < s.t_end:
                seg = s
                break
        if t < seg.t_ms:   # the move, then standing
            h = smoothstep(t - seg.t0, seg.move_s)
            d = seg.x - seg.x_from
            return seg.x_from + d * h[0], d * h[1], d * h[2], d * h[3]
        if t >= seg.t_end:
            return seg.x, 0.0, 0.0, 0.0
        up = smoothstep(t - seg.t_ms, RAMP_S)
        down = smoothstep(seg.t_end - t, RAMP_S)
        down = (down[0], -down[1], down[2], -down[3])   # d/dt of h(t_end - t)
        m = _mul(_mul(up, down), self._multisine(t - seg.t_ms))
        return seg.x + m[0], m[1], m[2], m[3]


    def _window(self, t: float) -> tuple[Segment | None, Jet]:
        """The segment whose multisine plays at t, and its fade's jet (or None)."""
        for seg in self.segments:
            if seg.t_ms <= t < seg.t_end:
                up = smoothstep(t - seg.t_ms, RAMP_S)
                down = smoothstep(seg.t_end - t, RAMP_S)
                return seg, _mul(up, (down[0], -down[1], down[2], -down[3]))
        return None, (0.0, 0.0, 0.0, 0.0)

    def rod(self, t: float) -> tuple[float, float]:
        """The rod pressure's reference at t (Pa) and its rate (Pa/s): held at
        ``p_rod_pa`` but for its multisine, faded with the position's, at each point."""
        if self.p_rod is None:
            raise ValueError("this excitation has no rod-pressure reference")
        seg, w = self._window(t)
        if seg is None:
            return self.p_rod, 0.0
        m = _mul(w, self._multisine(t - seg.t_ms, self.rod_components))
        return self.p_rod + m[0], m[1]


def operating_points(params: Params) -> tuple[float, ...]:
    """The reference's mean, then half its amplitude below and above (m): inside the
    range the default reference already takes the cylinder through."""
    r = params.reference
    return (r.mean_position_m, r.mean_position_m - 0.5 * r.amplitude_m,
            r.mean_position_m + 0.5 * r.amplitude_m)


def excitation(params: Params, seconds: float) -> Excitation:
    """The default experiments: from the reference's mean, at each of
    ``operating_points``, a multisine of ``seconds`` on the position and on the rod
    pressure's reference (about the config's)."""
    return Excitation(params.reference.mean_position_m, operating_points(params), seconds,
                      params.control.rod_pressure_reference_pa)
