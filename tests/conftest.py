"""Shared fixtures: the default parameters and fresh plants."""

from __future__ import annotations

import pytest

from ddhcd_rt.params import Params, default_params


@pytest.fixture(scope="session")
def params() -> Params:
    return default_params()
