"""What the controller node keeps beside its loop: its books (the per-sample records and
counts its summary is made of), its clock (the times of the frame being taken in and of
the sample's parts), systemd's watchdog rule, and the recorder of ``--record``."""

from __future__ import annotations

import time
from collections import Counter, deque

import can

from ddhcd_rt.control.law import Sample
from ddhcd_rt.core.rt import cpu_ticks, steal_share

HISTORY = 1 << 20   # per-sample records kept for the summary (35 min at 2 ms)


def recorder(path: str) -> can.Listener:
    """The recorder for ``--record PATH``: python-can's logger for its suffix; for ``.mf4``
    the batched MF4 writer (asammdf loads only then: the loop stays lean otherwise)."""
    if path.lower().endswith(".mf4"):
        from ddhcd_rt.wire.mf4 import BatchedMF4Writer

        return BatchedMF4Writer(path)
    return can.Logger(path)


class Books:
    """What the loop books per sample and counts (the summary's figures)."""

    def __init__(self) -> None:
        self.samples_run = 0      # samples the law stepped on in RUN
        self.caught_up = 0
        self.tracked = 0          # samples the law tracked while the drive held
        self.resumes_warm = 0     # resumes from the tracked state (no reset)
        self.compute_overruns = 0
        self.spins = 0            # polls that found nothing (the cost of poll mode)
        self.applied_sources: Counter[str] = Counter()   # the rig's reports, by source
        self.compute_us: deque[float] = deque(maxlen=HISTORY)
        # of each decided sample's time (us): the frames' taking in up to the law, the
        # law's step, its plan, the command's encode, its send (the syscall's share)
        self.phase_us: deque[tuple[float, ...]] = deque(maxlen=HISTORY)
        self.health_us: deque[float] = deque(maxlen=HISTORY)   # the health monitor, us
        self.health_skipped = 0   # samples the monitor gave up: the loop was behind
        self.errors: deque[float] = deque(maxlen=HISTORY)   # position error per RUN sample (m)
        self.pressure_errors: deque[float] = deque(maxlen=HISTORY)   # Pa
        self.decisions: deque[tuple[int, int, int]] = deque(maxlen=HISTORY)
        self.resume_u: list[float] = []   # max |u| of the first decision of each RUN
        # the platform over the loop: the CPUs' clock ticks at its start (/proc/stat), and
        # the share of their time the host stole (a VM's steal) by its end
        self._ticks0: tuple[int, int] | None = None
        self.steal_share: float | None = None

    def loop_started(self) -> None:
        self._ticks0 = cpu_ticks()

    def loop_ended(self) -> None:
        self.steal_share = steal_share(self._ticks0, cpu_ticks())

    def book_run(self, s: Sample, r: float, p_rod_ref: float) -> None:
        """Sample s stepped on in RUN, against the position reference r (m) and the rod
        pressure reference (Pa)."""
        self.samples_run += 1
        self.errors.append(s.position_m - r)
        self.pressure_errors.append(s.pressure_rod_pa - p_rod_ref)


class LoopClock:
    """The loop's times: monotonic s (heartbeat, last frame, the last sample's measurement)
    and perf_counter s (the frame being taken in, the parts of a decided sample)."""

    def __init__(self) -> None:
        self.hb_last = 0.0
        self.last_rx = time.monotonic()
        self.last_sample_t: float | None = None
        self.t_frame = 0.0
        self.t_out = 0.0          # the last command out
        self.phase = [0.0, 0.0, 0.0, 0.0]   # law in, law out, plan out, command encoded


class Watchdog:
    """systemd's watchdog: a ping each ``interval_s`` while the loop keeps its deadlines
    (at most 1 in 10 samples of the interval missed: a rare miss is counted and reported,
    not a reason to restart the controller)."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self.pings = 0
        self._last = 0.0
        self._mark = (0, 0)   # (samples, misses) at the last ping

    def due(self, now: float, samples: int, misses: int) -> bool:
        """Whether a ping goes out at ``now`` (monotonic s); counts it."""
        if now - self._last < self.interval_s:
            return False
        s0, m0 = self._mark
        self._mark, self._last = (samples, misses), now
        if (misses - m0) * 10 <= max(samples - s0, 1):
            self.pings += 1
            return True
        return False
