"""Stateful fuzzing of the rig's latch: hypothesis'
``RuleBasedStateMachine`` interleaves the samples the rig latches with valve commands
for any sample (near the rig's, far ahead, far behind, wrapped), any counter, any plan
length and modes, a valid CRC on each (what any node on the bus can send), and the
controller's heartbeat now and then. The invariant: nothing strokes that an accepted
command did not decide for that sample. Every pump or motor stroke at sample k is the
entry k - s of a command for sample s that the rig accepted while its next sample was s
or later, and whose plan reaches k; so a command for a sample ahead never strokes, and
nothing strokes later than a plan's reach (PlanLength - 1 samples) after the newest
command accepted.

A seeded run is part of the host tier (``derandomize``);
``DDHCD_FUZZ_EXAMPLES=N pytest -m fuzz`` is a longer, randomised one of every fuzzer.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from ddhcd_rt.config.params import default_params
from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP
from ddhcd_rt.wire import protocol as P
from plant_emulator.rig import RigNode

pytestmark = [pytest.mark.fuzz, pytest.mark.offline]

MODES = st.sampled_from([PUMP, IDLE, MOTOR])
EXAMPLES = int(os.environ.get("DDHCD_FUZZ_EXAMPLES", "60"))
RANDOM = os.environ.get("DDHCD_FUZZ_EXAMPLES") is not None


class _Bus:
    """Nothing to send to, nothing to receive: the machine hands frames in directly."""

    def send(self, msg, timeout=None):  # noqa: ANN001
        pass

    def recv(self, timeout=None):  # noqa: ANN001
        return None

    def shutdown(self):
        pass

    def fileno(self):
        return -1


class RigLatch(RuleBasedStateMachine):
    params = default_params()

    @initialize(realtime=st.booleans())
    def start(self, realtime):
        self.rig = RigNode(self.params, _Bus(), realtime=realtime, duration_s=1.0)
        self.k_next = 0
        self.accepted: dict[int, tuple[tuple[int, ...], tuple[int, ...], int]] = {}
        self.newest: int | None = None  # the newest accepted command's sample
        self.strokes: list[tuple[int, int, int]] = []
        real = self.rig.plant.set_decision

        def set_decision(bank, chamber, mode):
            if mode != IDLE:
                self.strokes.append((self.k_next, bank, mode))
            real(bank, chamber, mode)
        self.rig.plant.set_decision = set_decision
        self.checked = 0

    @rule(offset=st.one_of(st.integers(-10, 2), st.integers(-40000, 40000)),
          counter=st.integers(0, 15), length=st.integers(1, P.PLAN_MAX),
          data=st.data())
    def command(self, offset, counter, length, data):
        """A command with a valid CRC for sample k_next + offset (any 16-bit tag)."""
        mp = data.draw(st.lists(MODES, min_size=length, max_size=length))
        mr = data.draw(st.lists(MODES, min_size=length, max_size=length))
        tag = (self.k_next + offset) & 0xFFFF
        msg = self.rig.codec.valve_cmd(tag, mp, mr, counter)
        before = dict(self.rig.pending)
        self.rig._on_frame(msg, self.k_next, t_rx=0.0)
        for s, d in self.rig.pending.items():
            if s not in before or before[s] is not d:
                # stored now: never a sample ahead of the rig's next
                assert s <= self.k_next, (s, self.k_next)
                assert s + int(d.signals["PlanLength"]) > self.k_next
                self.accepted[s] = (tuple(mp), tuple(mr), length)
                self.newest = s if self.newest is None else max(self.newest, s)

    @rule()
    def heartbeat(self):
        hb = self.rig.codec.encode(P.CTRL_STATUS, {"State": 2, "Reason": 0, "GainsId": 0,
                                                   "Rejected": 0, "DeadlineMisses": 0},
                                   counter=self.k_next & 0xF)
        import time
        self.rig._on_frame(hb, self.k_next, t_rx=time.monotonic())

    @rule(n=st.integers(1, 12))
    def latch(self, n):
        for _ in range(n):
            self.rig._k = self.k_next
            self.rig._latch(self.k_next)
            self.k_next += 1

    @invariant()
    def every_stroke_was_decided_for_its_sample(self):
        for k, bank, mode in self.strokes[self.checked:]:
            # the source the rig says it used: the newest accepted command covering k
            covering = [s for s, (_, _, ln) in self.accepted.items() if s <= k < s + ln]
            assert covering, f"a stroke at sample {k} no accepted command covers"
            assert any((self.accepted[s][0] if bank == 0 else self.accepted[s][1])[k - s]
                       == mode for s in covering), (k, bank, mode)
            assert self.newest is not None and k < self.newest + P.PLAN_MAX
        self.checked = len(self.strokes)


RigLatch.TestCase.settings = settings(
    max_examples=EXAMPLES, stateful_step_count=60, deadline=None, derandomize=not RANDOM,
    suppress_health_check=[HealthCheck.too_slow])
test_nothing_strokes_that_no_accepted_command_decided = RigLatch.TestCase
