"""Position references r(t) (m) with the derivatives a feedforward needs, and the constant
rod-pressure reference (Sec. 5).

Every reference is a :class:`Trajectory`: called with t (s) it gives the position (m);
``jet(t)`` gives (r, dr/dt, d2r/dt2, d3r/dt3) in m, m/s, m/s^2, m/s^3, analytic where the
shape is, from a smoothing spline for a CSV. The servo law's model-inverse feedforward
(:mod:`ddhcd_rt.control.feedforward`) takes them from ``jet``.

Named references (the ``[reference]`` section gives their numbers):

- ``sine``: mean + amplitude sin(2 pi f t), the paper-like default, its amplitude faded
  in over ``fade_in_s`` (the motion starts from rest);
- ``move``: jerk-limited point-to-point moves (S-curve: velocity, acceleration and jerk
  limits) from mean to mean + amplitude and back, one every half period;
- ``step``: mean, then mean + amplitude from 0.5 s, through a reference prefilter (four
  real poles at 1/``prefilter_s``: position, velocity, acceleration continuous);
  ``prefilter_s = 0`` gives the bare step;
- ``trapezoid``: ramps between mean - amplitude and mean + amplitude, each ramp and each
  hold a quarter period (corners: the acceleration is an impulse, left out of ``jet``);
- ``hold``: the mean;
- a CSV file with columns ``t_s,position_m``: a cubic smoothing spline through the rows
  (scipy's ``make_smoothing_spline``, its smoothing chosen by generalised
  cross-validation), held after its end.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ddhcd_rt.config.params import ConfigError, Params

NAMES = ("sine", "move", "step", "trapezoid", "hold")

Jet = tuple[float, float, float, float]


class Trajectory:
    """A position reference: ``r(t)`` (m) and ``jet(t)``; ``lo``/``hi`` its range (m),
    ``period`` (s) if it repeats, else None; ``span_s`` how long from t = 0 it must be
    looked at to see all it asks (a repeating one: its start and one period)."""

    name = "trajectory"
    lo = hi = 0.0
    period: float | None = None
    span_s = 10.0

    def __call__(self, t: float) -> float:
        return self.jet(t)[0]

    def jet(self, t: float) -> Jet:  # pragma: no cover - every reference has its own
        raise NotImplementedError


class Sine(Trajectory):
    """mean + amp h(t) sin(w t): h rises from 0 to 1 over ``fade_in`` seconds (the quintic
    smoothstep 10 s^3 - 15 s^4 + 6 s^5, s = t/fade_in), so that the motion starts from
    rest; ``fade_in = 0``: the bare sine, whose 50 mm/s at t = 0 no drive can follow."""

    name = "sine"

    def __init__(self, mean: float, amp: float, f: float, fade_in: float = 0.0) -> None:
        self.mean, self.amp, self.w, self.fade = mean, amp, 2 * math.pi * f, fade_in
        self.lo, self.hi, self.period = mean - amp, mean + amp, 1.0 / f
        self.span_s = fade_in + self.period

    def _h(self, t: float) -> tuple[float, float, float, float]:
        T = self.fade
        if T <= 0.0 or t >= T:
            return 1.0, 0.0, 0.0, 0.0
        if t <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        s = t / T
        return (s ** 3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2 / T,
                60 * s * (1 - s) * (1 - 2 * s) / T ** 2, 60 * (1 - 6 * s + 6 * s * s) / T ** 3)

    def __call__(self, t: float) -> float:
        if self.fade > 0.0 and t < self.fade:
            return self.jet(t)[0]
        return self.mean + self.amp * math.sin(self.w * t)

    def jet(self, t: float) -> Jet:
        a, w = self.amp, self.w
        s, c = math.sin(w * t), math.cos(w * t)
        y = (s, w * c, -w * w * s, -w ** 3 * c)          # sin(wt) and its derivatives
        h = self._h(t)
        if h[0] == 1.0 and h[1] == 0.0:
            return self.mean + a * y[0], a * y[1], a * y[2], a * y[3]
        # (h y)^(n) by Leibniz
        return (self.mean + a * h[0] * y[0], a * (h[1] * y[0] + h[0] * y[1]),
                a * (h[2] * y[0] + 2 * h[1] * y[1] + h[0] * y[2]),
                a * (h[3] * y[0] + 3 * h[2] * y[1] + 3 * h[1] * y[2] + h[0] * y[3]))


class Hold(Trajectory):
    name = "hold"

    def __init__(self, mean: float) -> None:
        self.mean = self.lo = self.hi = mean

    def __call__(self, t: float) -> float:
        return self.mean

    def jet(self, t: float) -> Jet:
        return self.mean, 0.0, 0.0, 0.0


class Trapezoid(Trajectory):
    name = "trapezoid"

    def __init__(self, mean: float, amp: float, f: float) -> None:
        self.mean, self.amp, self.period = mean, amp, 1.0 / f
        self.lo, self.hi = mean - amp, mean + amp
        self.span_s = self.period

    def jet(self, t: float) -> Jet:
        mean, amp, period = self.mean, self.amp, self.period
        ph = (t / period) % 1.0
        v = 8 * amp / period
        if ph < 0.25:
            return mean - amp + 2 * amp * (ph / 0.25), v, 0.0, 0.0
        if ph < 0.5:
            return mean + amp, 0.0, 0.0, 0.0
        if ph < 0.75:
            return mean + amp - 2 * amp * ((ph - 0.5) / 0.25), -v, 0.0, 0.0
        return mean - amp, 0.0, 0.0, 0.0


class PrefilteredStep(Trajectory):
    """``base`` until ``t0``, then ``base + height`` through n = 4 real poles at 1/tau:
    r = base + height (1 - e^-s sum_{i<n} s^i/i!), s = (t - t0)/tau. Its m-th derivative
    (m < n) is height/tau^m d^m/ds^m of the same, in closed form: the step response's
    derivative is the impulse response s^(n-1) e^-s / (n-1)!, whose own derivatives are
    polynomials in s times e^-s."""

    name = "step"
    N = 4

    def __init__(self, base: float, height: float, t0: float, tau: float) -> None:
        self.base, self.h, self.t0, self.tau = base, height, t0, tau
        self.lo, self.hi = min(base, base + height), max(base, base + height)
        self.span_s = t0 + 12.0 * tau + 0.1   # the prefilter settled (e^-12 of it left)

    def jet(self, t: float) -> Jet:
        if t < self.t0:
            return self.base, 0.0, 0.0, 0.0
        if self.tau <= 0.0:
            return self.base + self.h, 0.0, 0.0, 0.0
        s, h, tau = (t - self.t0) / self.tau, self.h, self.tau
        e = math.exp(-s)
        # n = 4: step 1 - e(1 + s + s^2/2 + s^3/6); impulse g = s^3 e / 6
        r = self.base + h * (1.0 - e * (1.0 + s + s * s / 2 + s ** 3 / 6))
        g = s ** 3 / 6 * e
        g1 = (s * s / 2 - s ** 3 / 6) * e                      # d g / ds
        g2 = (s - s * s + s ** 3 / 6) * e                      # d2 g / ds2
        return r, h * g / tau, h * g1 / tau ** 2, h * g2 / tau ** 3


def scurve_times(distance: float, v_max: float, a_max: float, j_max: float
                 ) -> tuple[float, float, float]:
    """The three durations of a symmetric jerk-limited move over ``distance`` (m): (T_j,
    the jerk phases; T_a, the constant-acceleration phase; T_v, the cruise), with the peak
    velocity and acceleration as high as the limits and the distance allow."""
    d = abs(distance)
    if d == 0.0:
        return 0.0, 0.0, 0.0

    def accel(v: float) -> tuple[float, float]:   # (T_j, T_a) to reach v from rest
        if v * j_max <= a_max * a_max:             # a_max not reached
            return math.sqrt(v / j_max), 0.0
        tj = a_max / j_max
        return tj, v / a_max - tj

    def dist(v: float) -> float:                  # accelerate to v and back to rest
        tj, ta = accel(v)
        return v * (2 * tj + ta)

    if dist(v_max) <= d:
        tj, ta = accel(v_max)
        return tj, ta, (d - dist(v_max)) / v_max
    lo, hi = 0.0, v_max                           # the peak velocity that fits: bisect
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if dist(mid) <= d else (lo, mid)
    tj, ta = accel(lo)
    return tj, ta, 0.0


class Move(Trajectory):
    """Jerk-limited moves between ``lo`` and ``hi``, one starting every half period (up
    at 0 from ``lo``, where the drive rests, down at period/2), each a seven-phase
    S-curve: the jerk is +-j, 0 piecewise, and acceleration, velocity and position are its
    exact integrals (scipy's PPoly)."""

    name = "move"

    def __init__(self, lo: float, hi: float, period: float, v_max: float, a_max: float,
                 j_max: float) -> None:
        from scipy.interpolate import PPoly

        self.lo, self.hi, self.period, self.span_s = lo, hi, period, period
        tj, ta, tv = scurve_times(hi - lo, v_max, a_max, j_max)
        self.duration = 4 * tj + 2 * ta + tv
        if self.duration > period / 2:
            raise ConfigError(f"reference 'move': a move of {hi - lo:.4f} m takes "
                              f"{self.duration:.3f} s at v <= {v_max}, a <= {a_max}, "
                              f"j <= {j_max}, more than the half period {period / 2:.3f} s")
        phases = [(tj, j_max), (ta, 0.0), (tj, -j_max), (tv, 0.0), (tj, -j_max), (ta, 0.0),
                  (tj, j_max), (period / 2 - self.duration, 0.0)]
        bps, jerk = [0.0], []
        for dt, j in phases:
            if dt > 0.0:
                bps.append(bps[-1] + dt)
                jerk.append(j)
        half = PPoly(np.array([jerk]), np.array(bps)).antiderivative(3)
        self._p = [half.derivative(m) for m in range(4)]   # position (from 0), v, a, j

    def jet(self, t: float) -> Jet:
        ph = t % self.period
        half = self.period / 2
        sign, base = (1.0, self.lo) if ph < half else (-1.0, self.hi)
        tt = ph if ph < half else ph - half
        p = self._p
        return (base + sign * float(p[0](tt)), sign * float(p[1](tt)),
                sign * float(p[2](tt)), sign * float(p[3](tt)))


class Spline(Trajectory):
    """A CSV reference through a cubic smoothing spline (5 rows or more), or through the
    cubic that interpolates the rows and starts and ends at rest (fewer rows, or rows
    the smoothing spline cannot be fitted to: its problem is ill-posed for widely spread
    times); held (derivatives zero) before its first and after its last row. The law
    needs the jet up to the jerk, so the spline is cubic whatever the rows (a straight
    line through 2 rows had no third derivative). Raises ValueError when no cubic fits
    the rows (times too far apart for floating point)."""

    name = "csv"

    def __init__(self, t: np.ndarray, x: np.ndarray) -> None:
        from scipy.interpolate import make_interp_spline, make_smoothing_spline

        self.t0, self.t1 = float(t[0]), float(t[-1])
        self.span_s = self.t1 + 0.5
        spl = None
        if len(t) >= 5:
            with np.errstate(all="ignore"):
                try:
                    spl = make_smoothing_spline(t, x)
                except (ValueError, np.linalg.LinAlgError):
                    spl = None  # ill-posed: the interpolating cubic instead
            if spl is not None and not np.all(np.isfinite(spl.c)):
                spl = None
        if spl is None:
            with np.errstate(all="ignore"):
                spl = make_interp_spline(t, x, k=3, bc_type="clamped")
            if not np.all(np.isfinite(spl.c)):
                raise ValueError("no cubic through these rows (times too far apart)")
        self._d = [spl.derivative(m) if m else spl for m in range(4)]
        self._end = (float(spl(self.t0)), float(spl(self.t1)))
        grid = np.linspace(self.t0, self.t1, max(200, 20 * len(t)))
        y = spl(grid)
        self.lo, self.hi = float(min(y.min(), x.min())), float(max(y.max(), x.max()))

    def jet(self, t: float) -> Jet:
        if t <= self.t0:
            return self._end[0], 0.0, 0.0, 0.0
        if t >= self.t1:
            return self._end[1], 0.0, 0.0, 0.0
        d = self._d
        return float(d[0](t)), float(d[1](t)), float(d[2](t)), float(d[3](t))


class Sampled(Trajectory):
    """A plain function r(t) (m) as a reference: its derivatives by central differences
    over ``h`` (s), for callers that bring their own function (the servo law needs the
    jet; the named references and CSV files have theirs in closed form)."""

    name = "function"

    def __init__(self, fn, h: float = 1e-3) -> None:  # noqa: ANN001
        self.fn, self.h = fn, h

    def __call__(self, t: float) -> float:
        return self.fn(t)

    def jet(self, t: float) -> Jet:
        f, h = self.fn, self.h
        f0, fp, fm, fp2, fm2 = f(t), f(t + h), f(t - h), f(t + 2 * h), f(t - 2 * h)
        return (f0, (fp - fm) / (2 * h), (fp - 2 * f0 + fm) / (h * h),
                (fp2 - 2 * fp + 2 * fm - fm2) / (2 * h ** 3))


def as_trajectory(ref) -> Trajectory:  # noqa: ANN001
    """``ref`` if it is a :class:`Trajectory`, else the function wrapped (``Sampled``)."""
    return ref if hasattr(ref, "jet") else Sampled(ref)


def position_reference(params: Params, name: str | None = None) -> Trajectory:
    """The position reference by name or CSV path (``None``: the configured one)."""
    rc = params.reference
    name = name or rc.name
    mean, amp, f = rc.mean_position_m, rc.amplitude_m, rc.frequency_hz
    stroke = params.cylinder.stroke_m
    ref: Trajectory
    if name == "sine":
        ref = Sine(mean, amp, f, rc.fade_in_s)
    elif name == "move":
        ref = Move(mean, mean + amp, 1.0 / f, rc.velocity_max_m_s,
                   rc.acceleration_max_m_s2, rc.jerk_max_m_s3)
    elif name == "trapezoid":
        ref = Trapezoid(mean, amp, f)
    elif name == "step":
        ref = PrefilteredStep(mean, amp, 0.5, rc.prefilter_s)
    elif name == "hold":
        ref = Hold(mean)
    else:
        ref = _csv_reference(Path(name))
    if ref.lo < 0 or ref.hi > stroke:
        raise ConfigError(f"reference {name!r}: spans [{ref.lo:.4f}, {ref.hi:.4f}] m, "
                          f"outside the stroke [0, {stroke}] m")
    return ref


def _csv_reference(path: Path) -> Trajectory:
    """A CSV reference (columns ``t_s,position_m``). Every row is checked: numbers,
    finite, times strictly increasing; a refusal names the file's line."""
    if path.suffix.lower() != ".csv":
        raise ConfigError(f"reference {str(path)!r}: not one of {', '.join(NAMES)} nor a "
                          ".csv file")
    where = f"reference {str(path)!r}"
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            if not reader.fieldnames or not {"t_s", "position_m"} <= set(reader.fieldnames):
                raise ConfigError(f"{where}: needs a header with the columns t_s,position_m")
            ts, xs = [], []
            for row in reader:
                line = reader.line_num
                try:
                    tt, xx = float(row["t_s"]), float(row["position_m"])
                except (TypeError, ValueError):
                    raise ConfigError(f"{where}, line {line}: t_s and position_m must be "
                                      f"numbers, got {row.get('t_s')!r}, "
                                      f"{row.get('position_m')!r}") from None
                if not (math.isfinite(tt) and math.isfinite(xx)):
                    raise ConfigError(f"{where}, line {line}: t_s and position_m must be "
                                      f"finite, got {tt!r}, {xx!r}")
                if ts and tt <= ts[-1]:
                    raise ConfigError(f"{where}, line {line}: t_s {tt!r} does not increase "
                                      f"(the row before has {ts[-1]!r})")
                ts.append(tt)
                xs.append(xx)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: not a text file") from None
    if len(ts) < 2:
        raise ConfigError(f"{where}: needs at least 2 rows")
    try:
        return Spline(np.array(ts), np.array(xs))
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"{where}: cannot fit a reference through its {len(ts)} rows "
                          f"({exc})") from None


def time_scaled(ref: Trajectory, s: float) -> Trajectory:
    """``ref`` played ``1/s`` times slower (0 < s <= 1): r_s(t) = r(s t); velocities scale
    by s, accelerations by s^2, jerks by s^3 (``--shape``)."""
    return _Scaled(ref, s)


class _Scaled(Trajectory):
    def __init__(self, ref: Trajectory, s: float) -> None:
        self.ref, self.s = ref, s
        self.name, self.lo, self.hi = f"{ref.name}*{s:.3f}", ref.lo, ref.hi
        self.period = None if ref.period is None else ref.period / s
        self.span_s = ref.span_s / s

    def jet(self, t: float) -> Jet:
        r, v, a, j = self.ref.jet(self.s * t)
        s = self.s
        return r, v * s, a * s * s, j * s ** 3


def delayed(ref: Trajectory, t0_s: float) -> Trajectory:
    """``ref`` started at ``t0_s`` (s) instead of 0, standing at its start before then
    (a controller that starts against a rig whose sample clock has run for a while)."""
    return _Delayed(ref, t0_s)


class _Delayed(Trajectory):
    def __init__(self, ref: Trajectory, t0_s: float) -> None:
        self.ref, self.t0 = ref, t0_s
        self.name, self.lo, self.hi = f"{ref.name}@{t0_s:g}s", ref.lo, ref.hi
        self.period = ref.period
        self.span_s = ref.span_s + t0_s

    def jet(self, t: float) -> Jet:
        if t < self.t0:
            return self.ref.jet(0.0)[0], 0.0, 0.0, 0.0
        return self.ref.jet(t - self.t0)
