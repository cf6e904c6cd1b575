"""Shared fixtures: the default parameters and fresh plants."""

from __future__ import annotations

import pytest

from ddhcd_rt.config.params import Params, default_params


@pytest.fixture(scope="session")
def params() -> Params:
    return default_params()


@pytest.fixture
def wait_for_command():
    """``wait_for_command(bus, k, timeout_s)``: block until a valve command for sample k or
    later is on the bus (the loop runs); return the sample seen."""
    from ddhcd_rt.wire import protocol as P
    from ddhcd_rt.wire.bus import open_bus

    def wait(bus_spec: str, sample: int, timeout_s: float = 600.0) -> int:
        codec = P.Codec()
        with open_bus(bus_spec, receive_ids=(P.VALVE_CMD,)) as watch:
            while True:
                m = watch.recv(timeout=timeout_s)
                assert m is not None, f"no valve command on {bus_spec} for {timeout_s} s"
                k = int(codec.decode(m).signals["Sample"])
                if k >= sample:
                    return k

    return wait
