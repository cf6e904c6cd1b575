"""A scripted "law" for the controller node: the modes of both banks for each sample come
from a schedule, not from feedback, and every measurement is checked against the step's
limits first. The node around it is the product's own (the latch rule, the plans, the
state machine, the dead-peer and bad-frame holds), so an experiment meets the rig exactly
as the controller does."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.law import Decisions, Sample
from ddhcd_rt.core.errors import ConfigError
from ddhcd_rt.core.timing import IDLE, decision_chamber

#: modes (piston, rod) for a sample, by the sample's index in the step (0: its first) and
#: its absolute index (which chamber a decision goes to is a function of that)
Schedule = Callable[[int, int], tuple[int, int]]


@dataclass(frozen=True)
class Limits:
    """What an experiment may do to the rig; any measurement beyond ends it (SI)."""

    position_min_m: float
    position_max_m: float
    velocity_max_m_s: float
    pressure_max_pa: float
    pressure_min_pa: float

    @classmethod
    def default(cls, params: Params) -> Limits:
        """10 % of the stroke from each end stop, 0.1 m/s, the relief setting less 20 bar,
        and 2 bar above vacuum (gauge -0.8 bar)."""
        c = params.cylinder
        return cls(position_min_m=0.1 * c.stroke_m, position_max_m=0.9 * c.stroke_m,
                   velocity_max_m_s=0.1,
                   pressure_max_pa=params.relief.pressure_pa - 20e5,
                   pressure_min_pa=-0.8e5)

    @classmethod
    def load(cls, path: str | Path, params: Params) -> Limits:
        """``[limits]`` of a TOML file, each key optional (the defaults for the rest)."""
        try:
            raw = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read the limits: {exc}") from None
        sec = raw.get("limits")
        if not isinstance(sec, dict):
            raise ConfigError(f"{path}: no [limits] section")
        known = {f.name for f in fields(cls)}
        for key, v in sec.items():
            if key not in known:
                raise ConfigError(f"{path}: limits.{key}: unknown key (known: "
                                  f"{', '.join(sorted(known))})")
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ConfigError(f"{path}: limits.{key}: want a finite number, got {v!r}")
        out = replace(cls.default(params), **{k: float(v) for k, v in sec.items()})
        if not (out.position_min_m < out.position_max_m and out.velocity_max_m_s > 0
                and out.pressure_min_pa < out.pressure_max_pa):
            raise ConfigError(f"{path}: limits: want position_min_m < position_max_m, "
                              "velocity_max_m_s > 0, pressure_min_pa < pressure_max_pa")
        return out

    def check(self, s: Sample, v_m_s: float) -> str | None:
        """None if the measurement is within the limits, else which limit and the value."""
        for name, value in (("pressure_piston", s.pressure_piston_pa),
                            ("pressure_rod", s.pressure_rod_pa)):
            if not math.isfinite(value):
                return f"{name} not finite"
            if value > self.pressure_max_pa:
                return f"{name} {value / 1e5:.1f} bar > {self.pressure_max_pa / 1e5:.1f} bar"
            if value < self.pressure_min_pa:
                return f"{name} {value / 1e5:.1f} bar < {self.pressure_min_pa / 1e5:.1f} bar"
        x = s.position_m
        if not math.isfinite(x):
            return "position not finite"
        if not self.position_min_m <= x <= self.position_max_m:
            return (f"position {x * 1e3:.1f} mm outside {self.position_min_m * 1e3:.1f}.."
                    f"{self.position_max_m * 1e3:.1f} mm")
        if abs(v_m_s) > self.velocity_max_m_s:
            return f"velocity {v_m_s * 1e3:.1f} mm/s beyond {self.velocity_max_m_s * 1e3:.0f} mm/s"
        return None


class LimitWatch:
    """``limits`` checked sample by sample, the velocity from consecutive positions
    (``ts``: the sample period, s); ``reset`` forgets the last position (a new start)."""

    def __init__(self, limits: Limits, ts: float) -> None:
        self.limits, self.ts = limits, ts
        self._last: tuple[int, float] | None = None

    def reset(self) -> None:
        self._last = None

    def check(self, s: Sample) -> str | None:
        """None within the limits, else which limit and the value."""
        v = 0.0
        if self._last is not None and s.k > self._last[0]:
            v = (s.position_m - self._last[1]) / ((s.k - self._last[0]) * self.ts)
        self._last = (s.k, s.position_m)
        return self.limits.check(s, v)


class _Stand:
    """What the node reads of a gain set: an id for its heartbeat, unit norms."""

    id = "000000000000"
    norm = (1.0, 1.0, 1.0, 1.0)


class ScriptedLaw:
    """Plays ``schedule`` from the first sample the node runs on (its index 0), until
    ``length`` samples are played or a limit trips; idle from then on (``done``). The
    plans the node sends are the schedule's own next samples (idle once tripped or past
    the end), so a late command costs the experiment nothing.

    ``trip``: the first limit exceeded (or the node's hold), with its sample; ``held``:
    the hold's reason when the trip is the node's hold, not a limit; ``applied_modes``:
    what the rig said it applied, by sample (its echo)."""

    def __init__(self, params: Params, schedule: Schedule, length: int, limits: Limits
                 ) -> None:
        self.n = params.ddm.chambers_per_bank
        self.ts = params.ddm.sample_period_s
        self.schedule, self.length, self.limits = schedule, length, limits
        self.g = _Stand()
        self.law = "scripted"   # what the node's summary says ran (no control law)
        self.r = math.nan
        self.p_rod_ref = math.nan
        self.u = [0.0, 0.0]
        self.x_hat = (math.nan, math.nan, math.nan, math.nan)
        self.k0: int | None = None
        self.k = -1
        self.trip: tuple[int, str] | None = None
        self.held: str | None = None   # the trip is a hold of the node: why (not a limit)
        self._watch = LimitWatch(limits, self.ts)
        self.applied_modes: dict[int, tuple[int, int]] = {}
        self.faults = 0

    def rod_reference_pa(self, k: int) -> float:
        """No rod-pressure reference: the schedule commands the banks directly."""
        return math.nan

    @property
    def done(self) -> bool:
        """The schedule is over (played to its end, or a limit tripped)."""
        return self.trip is not None or (self.k0 is not None and self.k + 1 - self.k0
                                         >= self.length)

    def reset(self, sample: Sample | None = None) -> None:
        """The node starts the law at ``sample``: the schedule begins at the next sample.
        Without a sample (the end of the node's warm-up) everything is forgotten. A
        second start is the node resuming after a hold (a dead peer, a bad or late
        frame): the experiment does not go on, it ends there, idle."""
        if sample is None:
            self.k0, self.k, self.trip, self.held = None, -1, None, None
            self._watch.reset()
            self.applied_modes.clear()
            return
        if self.k0 is not None:
            if self.trip is None:
                self.trip = (sample.k, "the node held (a dead peer, a bad or late frame) "
                                       "and resumed: the experiment ended at the hold")
                self.held = "resumed"
            self._watch.reset()
            return
        self.k0 = sample.k + 1
        self._watch.reset()

    def _modes(self, k: int) -> tuple[int, int]:
        if self.k0 is None or self.trip is not None:
            return IDLE, IDLE
        i = k - self.k0
        return self.schedule(i, k) if 0 <= i < self.length else (IDLE, IDLE)

    def step(self, s: Sample) -> Decisions:
        """Decisions for sample s.k + 1: the schedule's, unless a limit tripped."""
        if self.k0 is None:
            self.reset(s)
        why = self._watch.check(s)
        if self.trip is None and why is not None:
            self.trip = (s.k, why)
        self.k = s.k
        k1 = s.k + 1
        mp, mr = self._modes(k1)
        return Decisions(k1, decision_chamber(k1, self.n, mp), mp,
                         decision_chamber(k1, self.n, mr), mr, float(mp), float(mr))

    def plan(self, horizon: int) -> list[tuple[int, int]]:
        """The schedule's decisions for samples k + 2 .. k + horizon."""
        return [self._modes(self.k + 1 + j) for j in range(1, horizon)]

    def prefetch(self, k_until: int) -> None:
        """Nothing to prepare: the schedule is a function of the sample."""

    def applied(self, k: int, modes: tuple[int, int]) -> None:
        self.applied_modes[k] = modes

    def track(self, s: Sample | None = None) -> bool:
        """A schedule has no state to keep through a hold: nothing tracked."""
        return False

    def resume(self, s: Sample) -> bool:
        """A hold ends the experiment (``reset``): never resumed where it was."""
        return False

    def adopt(self, gains: Any) -> tuple[Any, Any]:
        raise RuntimeError("a scripted experiment takes no gain set")
