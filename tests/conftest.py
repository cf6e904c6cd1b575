"""Shared fixtures of every tier: the default parameters, the shipped gain set and one
designed with other weights, a fake bus, waiting for a running loop, and a loop that
adopts every gain set it is handed (for the gain service without a loop).

Tiers: ``tests/unit`` (one component, in process), ``tests/integration`` (nodes over a
bus, processes, real time, and the long checks: the fuzzers, the stiff reference
agreement; marked ``integration``), ``tests/vcan`` (over SocketCAN, in a
kernel with CAN: ``bash tests/vcan/run``). ``pytest -m "not integration"`` is the fast
tier.
"""

from __future__ import annotations

import errno
from collections import deque
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from ddhcd_rt.config.params import Params, default_params
from ddhcd_rt.runtime.swap import GainSwaps, SwapRequest

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    """Marks the integration tier; of it, every test not marked ``offline`` (one that runs
    nodes in real time) goes to the xdist group ``realtime``: one worker runs them one
    after another, as a machine that runs a loop runs nothing else in real time beside
    it, while the other worker takes the unit tier and the offline checks (the other
    core loaded: what the real-time tests must stand)."""
    for item in items:
        if (HERE / "integration") in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.integration)
            if item.get_closest_marker("offline") is None:
                item.add_marker(pytest.mark.xdist_group("realtime"))


class FakeBus(can.BusABC):
    """A python-can bus for tests: keeps what is sent (``sent``), hands out what is put in
    ``inbox``; ``full_for=n`` refuses the first n sends with ``code`` (ENOBUFS: a full
    transmit queue); with ``inner``, it wraps another bus and passes each sent frame
    through ``edit(msg, n) -> frames`` on the way (a fault injector)."""

    def __init__(self, *, inner: can.BusABC | None = None,
                 edit: Callable[[can.Message, int], list[can.Message]] | None = None,
                 full_for: int = 0, code: int = errno.ENOBUFS) -> None:
        self.inner, self.edit = inner, edit
        self.full_for, self.code = full_for, code
        self.sent: list[can.Message] = []
        self.inbox: deque[can.Message] = deque()
        self.attempts = 0
        super().__init__(channel="fake")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.attempts += 1
        if self.attempts <= self.full_for:
            raise can.CanOperationError("Failed to transmit: No buffer space available",
                                        self.code)
        self.sent.append(msg)
        if self.inner is not None:
            for m in (self.edit(msg, len(self.sent)) if self.edit else [msg]):
                self.inner.send(m, timeout)

    def _recv_internal(self, timeout: float | None):
        if self.inner is not None:
            return self.inner.recv(timeout), False
        return (self.inbox.popleft() if self.inbox else None), False

    def shutdown(self) -> None:
        if self.inner is not None:
            self.inner.shutdown()
        super().shutdown()


@pytest.fixture(scope="session")
def fake_bus() -> type[FakeBus]:
    """The FakeBus class (session-scoped: usable in hypothesis tests)."""
    return FakeBus


@pytest.fixture(scope="session")
def params() -> Params:
    return default_params()


@pytest.fixture(scope="session")
def gains(params):
    """The shipped gain set, validated for the default parameters."""
    from ddhcd_rt.control.gains import default_gains_path, load

    return load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)


@pytest.fixture(scope="session")
def soft_doc(tmp_path_factory, params):
    """A set designed with other LQR weights and the paper's law (the shipped one is the
    servo form): the same drive, so the same fingerprint; uploading it switches the law."""
    import json

    from ddhcd_rt.control.gains import default_gains_path
    from ddhcd_rt.design.lqr import design

    d = tmp_path_factory.mktemp("soft")
    (d / "soft.toml").write_text('[control]\nr_piston = 0.3\nr_rod = 0.3\ntracking = "paper"\n')
    from ddhcd_rt.config.params import load_params

    doc = design(load_params(d / "soft.toml"))
    shipped = json.loads(default_gains_path().read_text())
    assert doc["fingerprint"] == shipped["fingerprint"] and doc["id"] != shipped["id"]
    return doc


@pytest.fixture
def cantools_plot(tmp_path):
    """``cantools_plot(log)``: ``python -m cantools plot`` of a ``candump -L`` log of a run
    with the project's DBC (position and both pressures); asserts it drew a PNG."""
    import subprocess
    import sys

    from ddhcd_rt.wire.protocol import dbc_path

    def plot(log, timeout=600):
        out = tmp_path / "cantools.png"
        with open(log) as fh:
            p = subprocess.run([sys.executable, "-m", "cantools", "plot", str(dbc_path()),
                                "POSITION.Position", "PRESSURE.Pressure*", "-o", str(out)],
                               stdin=fh, capture_output=True, text=True, timeout=timeout)
        assert p.returncode == 0, p.stderr
        assert out.read_bytes()[:4] == b"\x89PNG"

    return plot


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


class AdoptingLoop(GainSwaps):
    """A control loop that takes each gain-swap request at once: adopted from sample
    ``k_first``, ``on_adopt(gains)`` called (a test's record of the running set). For the
    gain service's tests, where no loop runs."""

    def __init__(self, k_first: int = 1, on_adopt=None) -> None:
        super().__init__()
        self.k_first, self.on_adopt = k_first, on_adopt

    def request(self, gains, source, timeout_s=5.0):
        req = SwapRequest(gains, source)
        self.adopted(req, self.k_first, previous="", bump=0.0)
        if self.on_adopt is not None:
            self.on_adopt(gains)
        return req.first_sample


@pytest.fixture(scope="session")
def adopting_loop() -> type[AdoptingLoop]:
    return AdoptingLoop
