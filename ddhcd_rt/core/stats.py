"""Summaries of timing samples, one definition for every node, benchmark and report."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def percentiles(xs: Iterable[float] | np.ndarray, scale: float = 1.0) -> dict[str, float]:
    """``{"p50", "p99", "max", "n"}`` of the finite values of ``xs`` times ``scale`` (e.g.
    1e6 for seconds to microseconds); numpy's linear percentile. Empty: NaN (null in the
    JSON) and n = 0."""
    a = np.asarray(list(xs) if not isinstance(xs, np.ndarray) else xs, dtype=float)
    a = a[np.isfinite(a)] * scale
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}
