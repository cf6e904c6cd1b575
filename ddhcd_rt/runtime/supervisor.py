"""The controller's states and their reasons as a pure state machine: events in (a sample
complete, a reason to hold, the rig's report of what it applied, READY, shutdown), the
action for each sample out. No clock, no bus, no control law: the node
(``runtime.node``) does the I/O and the timing and carries the actions out, so every
rule here is tested with plain calls (tests/unit/test_supervisor.py).

States (the DBC's value table): INIT -> READY (waiting for a consistent stream) -> RUN;
HOLD (all idle, the load holds) on any reason to hold; back to RUN after
``resume_samples`` consistent samples in a row, with a bumpless restart of the law. In
READY a reason to hold keeps READY (with the reason). The rig idling too many samples of
a run (``idled_hold`` of the last ``IDLED_WINDOW``) is a reason to hold (``rig_idled``).
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from ddhcd_rt.wire.protocol import Reason, State

TRANSITIONS = 5000   # the last state changes kept (the summary has them)
IDLED_WINDOW = 50    # samples: the window of the rig_idled rule
MISS_SAMPLES = 100   # the first deadline misses named in the summary


class Action(enum.Enum):
    """What the node does with a complete sample k."""

    DECIDE = "decide"      # the law steps on k; command k + 1 with its plan
    RESUME = "resume"      # the law restarts from k (bumpless), then as DECIDE
    CATCH_UP = "catch_up"  # the law steps on k, no command: the rig is on the plan
    IDLE = "idle"          # command k + 1 idle, with an idle plan
    NONE = "none"          # nothing: holding, and k too old to count towards a resume


@dataclass(frozen=True)
class Transition:
    """A change of state or reason, at sample ``sample`` (the last sample completed)."""

    sample: int
    state: State
    reason: Reason
    previous: State


class Supervisor:
    """RUN/HOLD and the books of it: holds, sample timeouts, deadline misses (samples of
    this run the rig idled), the first sample run, the last ``TRANSITIONS`` changes.
    ``on_transition`` is called with each change (the node logs and times it)."""

    def __init__(self, resume_samples: int = 3, idled_hold: int = 5,
                 on_transition: Callable[[Transition], None] | None = None) -> None:
        self.resume_samples = resume_samples
        self.idled_hold = idled_hold
        self.on_transition = on_transition
        self.state = State.INIT
        self.reason = Reason.none
        self.transitions: deque[Transition] = deque(maxlen=TRANSITIONS)
        self.good_run = 0          # consistent samples in a row, towards a resume
        self.run_from = 0          # the first sample the law commands in this run
        self.first_run_sample: int | None = None
        self.holds = 0
        self.sample_timeouts = 0
        self.deadline_misses = 0
        self.miss_samples: list[int] = []
        self._idled: deque[int] = deque(maxlen=IDLED_WINDOW)

    @property
    def running(self) -> bool:
        return self.state == State.RUN

    def set(self, state: State, reason: Reason, k: int) -> None:
        """Go to ``state`` with ``reason`` at sample k."""
        if state == State.HOLD and self.state != State.HOLD:
            self.holds += 1
        if reason == Reason.sample_timeout and self.reason != Reason.sample_timeout:
            self.sample_timeouts += 1
        if state == State.RUN and self.state != State.RUN:
            self.run_from = k + 1
            if self.first_run_sample is None:
                self.first_run_sample = k
        if state != self.state or reason != self.reason:
            t = Transition(k, state, reason, self.state)
            self.transitions.append(t)
            if self.on_transition is not None:
                self.on_transition(t)
        self.state, self.reason = state, reason

    def ready(self) -> None:
        """Bus up, gains valid: waiting for a consistent stream."""
        self.set(State.READY, Reason.waiting_for_stream, -1)

    def hold(self, reason: Reason | str, k: int) -> None:
        """HOLD (all idle) with ``reason`` (a Reason or its DBC name) at sample k; in READY,
        stay READY with it. The count towards a resume starts again."""
        reason = Reason[reason] if isinstance(reason, str) else reason
        if self.state in (State.RUN, State.READY, State.HOLD):
            self.set(State.READY if self.state == State.READY else State.HOLD, reason, k)
        self.good_run = 0

    def shutdown(self, k: int) -> None:
        self.set(self.state, Reason.shutdown, k)

    def sample(self, k: int, consecutive: bool, behind: bool) -> Action:
        """Sample k is complete: ``consecutive`` (it follows the last one), ``behind`` (the
        next sample was due before it was taken in). Out of order is a reason to hold; a
        sample behind is caught up on in RUN and ignored otherwise; in READY or HOLD the
        ``resume_samples``-th consistent sample in a row resumes."""
        if not consecutive:
            self.hold(Reason.out_of_order, k)
        if behind:
            return Action.CATCH_UP if self.running else Action.NONE
        if self.running:
            return Action.DECIDE
        self.good_run += 1
        if self.good_run >= self.resume_samples:
            self.set(State.RUN, Reason.none, k)
            return Action.RESUME
        return Action.IDLE

    def rig_applied(self, k: int, source: str, consecutive: bool) -> bool:
        """The rig's report of sample k (``source``: fresh, planned, idled, late, none);
        whether the law follows it (k follows the last sample: in RUN, and in a hold, which
        the law tracks). An idled sample
        that this run commanded is a deadline miss; ``idled_hold`` of them in the last
        ``IDLED_WINDOW`` samples hold (``rig_idled``). Idled samples of a hold, or before
        this run's first command, are not misses."""
        if source == "none":
            return False
        follow = consecutive
        if source == "idled" and self.running and k >= self.run_from:
            self.deadline_misses += 1
            self._idled.append(k)
            if len(self.miss_samples) < MISS_SAMPLES:
                self.miss_samples.append(k)
            recent = sum(1 for i in self._idled if i > k - IDLED_WINDOW and i >= self.run_from)
            if recent >= self.idled_hold:
                self.hold(Reason.rig_idled, k + 1)  # the report of k came with sample k + 1
        return follow
