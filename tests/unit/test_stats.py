"""The one timing summary every node and benchmark reports."""

import math

from ddhcd_rt.core.stats import percentiles


def test_percentiles_of_finite_values_scaled_and_empty_is_null():
    got = percentiles([1e-6 * k for k in range(1, 101)] + [math.nan, math.inf], 1e6)
    assert got["n"] == 100 and math.isclose(got["max"], 100.0)
    assert math.isclose(got["p50"], 50.5) and math.isclose(got["p99"], 99.01)
    empty = percentiles([])
    assert empty["n"] == 0 and all(math.isnan(empty[k]) for k in ("p50", "p99", "max"))
