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


def pytest_runtest_logreport(report):
    """With ``DDHCD_VCAN_RESULTS`` set (the guest: ``tests/vcan/guest.sh``), each test's
    result goes to that file as it ends, the failure's text with it, written through to
    the host's disk: a guest that runs out of time still tells the host which tests
    passed, which failed and why (``tests/vcan/run`` prints them as they come)."""
    import os

    path = os.environ.get("DDHCD_VCAN_RESULTS")
    if not path or not (report.when == "call" or report.outcome != "passed"):
        return
    if report.when != "call" and report.outcome == "skipped":
        outcome = "skipped"
    elif report.when != "call":
        outcome = "error"    # a setup or teardown that failed
    else:
        outcome = report.outcome
    lines = [f"vcan-test: {outcome.upper()} {report.nodeid} ({report.duration:.1f} s)"]
    if outcome in ("failed", "error"):
        lines += [f"    {line}" for line in str(report.longrepr).splitlines()[-60:]]
    with open(path, "a") as fh:
        fh.write("\n".join(lines) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
