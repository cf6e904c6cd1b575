"""The controller's summary of a run, typed: what ``ddhcd run --summary FILE.json`` writes
and what the loopback, the fault runner and the tests read back (``from_dict``). The
JSON keys are the field names; a file with a key this version does not know is refused,
so a reader never silently misses a figure."""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

#: (sample, state, reason) of a change, as JSON has it
TransitionRow = tuple[int, str, str]


@dataclass
class ControllerSummary:
    """Units: samples are indices, times s (``transition_t``: monotonic clock of the
    controller's host), errors m (pressure: bar), compute times us (percentiles)."""

    gains_id: str
    state: str                                # at the end (DBC name)
    samples_run: int                          # samples the law stepped on in RUN
    last_sample: int                          # the last sample completed or given up
    first_run_sample: int | None = None       # the sample of the first RUN
    deadline_misses: int = 0                  # samples of a run the rig idled
    miss_samples: list[int] = field(default_factory=list)   # the first 100 of them
    holds: int = 0
    resumes: int = 0
    resume_u_max: float = 0.0                 # max |u| of the first decision of a resume
    sample_timeouts: int = 0
    transitions: list[TransitionRow] = field(default_factory=list)
    transition_t: list[float] = field(default_factory=list)
    resyncs: int = 0                          # the stream began again (a restarted rig)
    caught_up: int = 0                        # samples stepped on without a command
    tracked: int = 0                          # samples the law tracked while holding
    resumes_warm: int = 0                     # resumes from the tracked state, no reset
    rms_position_error_m: float | None = None     # over the samples run; None: none run
    max_position_error_m: float | None = None
    max_pressure_error_bar: float | None = None
    compute_us: dict[str, float] = field(default_factory=dict)
    compute_phases_us: dict[str, dict[str, float]] = field(default_factory=dict)
    compute_overruns: int = 0
    applied_sources: dict[str, int] = field(default_factory=dict)   # the rig's reports
    rejected_frames: dict[str, int] = field(default_factory=dict)   # by class
    error_frames: int = 0
    send_errors: dict[str, int] = field(default_factory=dict)       # by cause
    tx_retries: int = 0
    gain_switches: list[dict[str, Any]] = field(default_factory=list)
    gain_service: dict[str, Any] | None = None   # its counters; None: no service
    plan_horizon: int = 0
    spins: int = 0                            # polls that found nothing (poll mode)
    timing_floor: bool = False                # the law left out (a diagnostic run)
    law: str = "python"                       # which law ran: compiled, python, scripted
    watchdog_pings: int = 0
    bus: str | None = None                    # the bus it ran on (``ddhcd run``)
    # the chamber health monitor: the chambers declared failed ({bank, index, sample,
    # t_s, reason, strokes}), its state ("isolate", "detect" or "off") and per bank each
    # chamber's delivered fraction; its time per sample (us, after the command)
    chambers_failed: list[dict[str, Any]] = field(default_factory=list)
    health: str = "off"
    chamber_fractions: dict[str, list[float]] = field(default_factory=dict)
    health_us: dict[str, float] = field(default_factory=dict)
    health_skipped: int = 0                   # samples it gave up: the loop was behind
    # the share of the CPUs' time the host stole from READY to the loop's end (/proc/stat's
    # steal: a VM's platform taking the machine away); None where there is no such figure
    steal_share: float | None = None
    node: str = "controller"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ControllerSummary:
        """The summary of a JSON file; raises ValueError for a key it does not know or a
        missing required one (a file of another version, or not a controller's)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"not a controller summary of this version: unknown keys "
                             f"{', '.join(unknown)}")
        try:
            s = cls(**d)
        except TypeError as exc:
            raise ValueError(f"not a controller summary: {exc}") from None
        s.transitions = [(int(k), str(st), str(why)) for k, st, why in s.transitions]
        return s

    def state_at_stream_end(self) -> str:
        """The controller's state when the rig's stream ended (``during_stream``)."""
        during = during_stream(self.transitions)
        return during[-1][0] if during else self.state


def during_stream(transitions: list[TransitionRow]) -> list[tuple[str, str]]:
    """(state, reason) of each change of a controller while the rig's stream ran. The end
    of a stream is a silence, so the controller's last change before its shutdown is a
    hold on the sample timeout; that one and the shutdown are not the run's."""
    during = [(st, why) for _, st, why in transitions if why != "shutdown"]
    if during and during[-1][1] == "sample_timeout":
        during.pop()
    return during


def holds_during_stream(transitions: list[TransitionRow]) -> dict[str, int]:
    """A controller's HOLDs while the rig's stream ran (``during_stream``), by reason."""
    return dict(Counter(why for st, why in during_stream(transitions) if st == "HOLD"))
