"""The vcan tier: these tests need a kernel with CAN. ``tests/vcan/run`` gives them one
(here, or in a qemu guest); in the host-only run they are reported as skipped."""

from __future__ import annotations

import pytest

from ddhcd_rt.wire.bus import vcan_available


def pytest_collection_modifyitems(config, items):
    if vcan_available():
        return
    skip = pytest.mark.skip(reason="no vcan0 in this kernel: run tests/vcan/run")
    for item in items:
        if "tests/vcan" in str(item.fspath):
            item.add_marker(skip)
