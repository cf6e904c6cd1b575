"""Position references r(t) (m) and the constant rod-pressure reference (Sec. 5).

Named references: ``sine`` (the default, paper-like: mean + amplitude sin(2 pi f t)),
``trapezoid`` (ramps between mean - amplitude and mean + amplitude, each ramp and each
hold a quarter period), ``step`` (mean, then mean + amplitude from 0.5 s), ``hold`` (the
mean); or a CSV file with columns ``t_s,position_m`` (linear interpolation, held after
its end).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ddhcd_rt.config.params import ConfigError, Params

NAMES = ("sine", "trapezoid", "step", "hold")

Reference = Callable[[float], float]


def _trapezoid(mean: float, amp: float, f: float) -> Reference:
    period = 1.0 / f

    def r(t: float) -> float:
        ph = (t / period) % 1.0
        if ph < 0.25:
            return mean - amp + 2 * amp * (ph / 0.25)
        if ph < 0.5:
            return mean + amp
        if ph < 0.75:
            return mean + amp - 2 * amp * ((ph - 0.5) / 0.25)
        return mean - amp

    return r


def position_reference(params: Params, name: str | None = None) -> Reference:
    """The position reference by name or CSV path (``None``: the configured one)."""
    rc = params.reference
    name = name or rc.name
    mean, amp, f = rc.mean_position_m, rc.amplitude_m, rc.frequency_hz
    stroke = params.cylinder.stroke_m
    if name == "sine":
        ref: Reference = lambda t: mean + amp * math.sin(2 * math.pi * f * t)  # noqa: E731
        lo, hi = mean - amp, mean + amp
    elif name == "trapezoid":
        ref, lo, hi = _trapezoid(mean, amp, f), mean - amp, mean + amp
    elif name == "step":
        ref = lambda t: mean if t < 0.5 else mean + amp  # noqa: E731
        lo, hi = mean, mean + amp
    elif name == "hold":
        ref, lo, hi = (lambda t: mean), mean, mean  # noqa: E731
    else:
        ref, lo, hi = _csv_reference(Path(name))
    if lo < 0 or hi > stroke:
        raise ConfigError(f"reference {name!r}: spans [{lo:.4f}, {hi:.4f}] m, outside the "
                          f"stroke [0, {stroke}] m")
    return ref


def _csv_reference(path: Path) -> tuple[Reference, float, float]:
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
    t, x = np.array(ts), np.array(xs)
    return (lambda tt: float(np.interp(tt, t, x))), float(x.min()), float(x.max())


def is_periodic(params: Params, name: str | None = None) -> bool:
    return (name or params.reference.name) in ("sine", "trapezoid")
