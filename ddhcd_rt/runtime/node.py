"""The controller as a CAN node: frames in -> sample assembly and checks -> control law ->
command frame out, with the plan for the samples after it, once per sample
(docs/protocol.md). The rig's report of what it applied keeps the law's state right; a
sample that queued while the loop was away is caught up on without a command.

States (the DBC's value table): INIT (loading gains, warming up) -> READY (bus up, gains
valid, waiting for a consistent stream) -> RUN; HOLD (no sample for the plans reach, a
sample incomplete, out of order, failing E2E or older than the plans reach, the rig idling
samples of the run, or a non-finite value in the law: all idle, the load holds) back to
RUN after ``resume_samples`` consistent samples, with a bumpless restart; FAULT
(unrecoverable). Every state change has a reason, sent in the heartbeat and logged. The
lifecycle, the receive and send paths and the telemetry are the base's
(``wire.node.Node``); sample assembly is ``runtime.assembly``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from ddhcd_rt.control.law import Controller, Sample
from ddhcd_rt.core.errors import GainError
from ddhcd_rt.core.stats import percentiles
from ddhcd_rt.core.timing import IDLE
from ddhcd_rt.runtime import assembly as A
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import received_age
from ddhcd_rt.wire.node import Node
from ddhcd_rt.wire.protocol import Codec, Reason, State

log = logging.getLogger(__name__)

HISTORY = 1 << 20   # per-sample records kept for the summary (35 min at 2 ms)
TRANSITIONS = 5000  # the last state changes, in the summary
WAKE_S = 0.05       # the loop wakes at least this often (heartbeat, watchdog)


def _recorder(path: str) -> can.Listener:
    """The recorder for ``--record PATH``: python-can's logger for its suffix; for ``.mf4``
    the batched MF4 writer (asammdf loads only then: the loop stays lean otherwise)."""
    if path.lower().endswith(".mf4"):
        from ddhcd_rt.wire.mf4 import BatchedMF4Writer

        return BatchedMF4Writer(path)
    return can.Logger(path)


#: the parts of the controller's time of a decided sample (``compute_phases_us``)
PHASES = ("take_in", "law_step", "plan", "encode", "send")


class ControllerNode(Node):
    status_id, info_id = proto.CTRL_STATUS, proto.CTRL_INFO

    def __init__(self, controller: Controller, bus: can.BusABC | Callable[[], can.BusABC],
                 *, sample_period_s: float, n_chambers: int, duration_s: float | None = None,
                 resume_samples: int = 3, timeout_samples: float = 6.0,
                 valve_margin_s: float = 0.3e-3,
                 end_after_silence_s: float | None = None, record: str | None = None,
                 codec: Codec | None = None,
                 notify: Callable[[str], None] | None = None,
                 watchdog_interval_s: float = 0.5, ready_fd: int | None = None,
                 plan_horizon: int = 6, idled_hold: int = 5, spin_s: float = 0.0,
                 realtime: bool = True, timing_floor: bool = False) -> None:
        super().__init__(bus, accept_ids=proto.RIG_TO_CTRL, codec=codec, ready_fd=ready_fd)
        # a diagnostic: the law left out, every sample commanded idle (the load holds), so
        # the controller's time and the command latency are what the rest of the path,
        # the bus and the platform give (``ddhcd loopback --timing-floor``)
        self.timing_floor = timing_floor
        self.plan_horizon = plan_horizon   # modes per bank in a command (decision + plan)
        self.idled_hold = idled_hold       # HOLD when the rig idled this many of the last 50
        # poll mode: from spin_s before a sample is due until it is in, the loop polls the
        # bus instead of sleeping in it: a process that slept is slow for the first
        # ~100 us after its wake-up on this class of machine (docs/protocol.md, "Profile")
        self.spin_s = spin_s
        self.spins = 0                     # polls that found nothing (the cost of poll mode)
        self.log_every = self.codec.every_samples(proto.CTRL_LOG, sample_period_s)
        # what the rig says it applied at each sample: by source, and the recent idled ones
        self.applied_sources: Counter[str] = Counter()
        self.idled_samples: deque[int] = deque(maxlen=1000)
        self._run_from = 0   # the first sample commanded by the law in the present RUN
        self.compute_overruns = 0
        self.ctl = controller
        self.ts = sample_period_s
        self.n = n_chambers
        self.duration = duration_s
        self.resume_samples = resume_samples
        self.timeout_s = timeout_samples * sample_period_s
        self.valve_margin_s = valve_margin_s
        self.end_after_silence = end_after_silence_s
        self.status_cycle_s = self.codec.cycle_s(proto.CTRL_STATUS)
        # frames older than the plans reach are never used; younger late ones are caught
        # up on (the law steps, no command: the rig is on the plan). A rig in lock-step
        # has no deadlines: nothing is too old then.
        self.realtime = realtime
        self.asm = A.SampleAssembler(max(self.timeout_s, plan_horizon * sample_period_s)
                                     if realtime else math.inf)
        self.caught_up = 0
        self.state = State.INIT
        self.reason = Reason.none
        # the last TRANSITIONS state changes (sample, state, reason) and their monotonic
        # times (the fault runner measures detection latency with them)
        self.transitions: deque[tuple[int, str, str]] = deque(maxlen=TRANSITIONS)
        self.transition_t: deque[float] = deque(maxlen=TRANSITIONS)
        self.first_run_sample: int | None = None
        self.recorder = _recorder(record) if record else None
        self._flush_due = getattr(self.recorder, "flush_due", None)
        self.good_run = 0
        self.samples_run = 0
        self.deadline_misses = 0
        self.miss_samples: list[int] = []   # the first 100 samples that missed
        self.compute_us: deque[float] = deque(maxlen=HISTORY)
        # of each decided sample's time (us): the frames' taking in up to the law, the
        # law's step, its plan, the command's encode, its send (the syscall's share)
        self.phase_us: deque[tuple[float, ...]] = deque(maxlen=HISTORY)
        self.errors: deque[float] = deque(maxlen=HISTORY)   # position error per RUN sample (m)
        self.pressure_errors: deque[float] = deque(maxlen=HISTORY)
        self.decisions: deque[tuple[int, int, int]] = deque(maxlen=HISTORY)
        self.service: Any = None       # the GainServer, when uploads are served
        # where GAIN_REQ frames this loop receives go (a gain service without a socket of
        # its own: a bus without kernel filters); None: not received here
        self.gain_inbox: Callable[[can.Message], None] | None = None
        self.gain_switches: list[dict[str, Any]] = []
        self._swap: list[Any] | None = None   # [gain set, source, done, sample, error]
        self._swap_lock = threading.Lock()
        self.notify = notify
        self.watchdog_interval = watchdog_interval_s
        self.watchdog_pings = 0
        self._wd_last = 0.0
        self._wd_mark = (0, 0)          # (samples, misses) at the last ping
        self.holds = 0
        self.resume_u: list[float] = []   # max |u| of the first decision of each RUN
        self.sample_timeouts = 0
        self._hb_last = 0.0
        self._last_rx = time.monotonic()
        self._last_sample_t: float | None = None
        self._t_frame = 0.0   # perf_counter s: the frame being taken in
        self._t_out = 0.0     # perf_counter s: the last command out
        # perf_counter s of a decided sample: law in, law out, plan out, command encoded
        self._t_phase = [0.0, 0.0, 0.0, 0.0]

    @property
    def k_last(self) -> int:
        """The last sample completed or given up (full index)."""
        return self.asm.k_last

    # -- state ---------------------------------------------------------------------------
    def _set(self, state: State, reason: Reason, k: int) -> None:
        if state == State.HOLD and self.state != State.HOLD:
            self.holds += 1
        if reason == Reason.sample_timeout and self.reason != Reason.sample_timeout:
            self.sample_timeouts += 1
        if state == State.RUN and self.state != State.RUN:
            self._run_from = k + 1  # the first sample the law commands in this run
        if state == State.RUN and self.first_run_sample is None:
            self.first_run_sample = k
        if state != self.state or reason != self.reason:
            self.transitions.append((k, state.name, reason.name))
            self.transition_t.append(time.monotonic())
            log.info("sample %d: %s -> %s (%s)", k, self.state.name, state.name, reason.name)
        self.state, self.reason = state, reason

    def _hold(self, reason: Reason | str) -> None:
        """HOLD (all idle) with ``reason`` (a Reason, or its DBC name); in READY, stay
        READY with it."""
        reason = Reason[reason] if isinstance(reason, str) else reason
        if self.state in (State.RUN, State.READY, State.HOLD):
            self._set(State.READY if self.state == State.READY else State.HOLD, reason,
                      self.k_last)
        self.good_run = 0

    # -- frames out ----------------------------------------------------------------------
    def send(self, msg: can.Message, deadline: float = 0.0) -> bool:
        """The base's send, recorded (``--record``). A valve command that cannot go makes
        the rig idle that sample, the safe state."""
        msg.timestamp = time.time()
        ok = super().send(msg, deadline)
        if ok and self.recorder:
            self.recorder.on_message_received(msg)
        return ok

    def on_send_error(self, exc: can.CanError) -> None:
        # not a full queue: the bus is down (the socket reports it on whichever call comes
        # first, a send or a receive): hold, as a failed receive does
        self._hold(Reason.bus_error)

    def on_bus_error(self, exc: can.CanError, timeout: float) -> None:
        self._hold(Reason.bus_error)
        time.sleep(self.ts)  # a bus that went down: poll, do not spin

    def _cmd(self, k: int, modes_p: list[int], modes_r: list[int]) -> None:
        """The command for sample k: per bank the decision and the plan after it."""
        c = self.alive.next(proto.VALVE_CMD)
        # the command must be on the bus before the rig's latch: one sample period after
        # the measurement came, less the valve margin
        t = self._last_sample_t or time.monotonic()
        msg = self.codec.valve_cmd(k, modes_p, modes_r, c)
        self._t_phase[3] = time.perf_counter()
        self.send(msg, deadline=t + self.ts - self.valve_margin_s)
        self._t_out = time.perf_counter()  # the command is out: the controller's time ends
        if self._flush_due is not None:  # an MF4 recording writes its batch in the slack
            self._flush_due()

    def _idle(self, k: int) -> None:
        """Idle for sample k and, as its plan, for the samples after it (the horizon): a
        rig that misses the next command keeps every chamber idle by the plan, as this
        controller asked, rather than for want of one."""
        idle = [IDLE] * self.plan_horizon
        self._cmd(k, idle, idle)

    def status_signals(self) -> dict[str, Any]:
        return {"State": int(self.state), "Reason": int(self.reason),
                "GainsId": int(self.ctl.g.id[:2], 16), "Rejected": self.rx.total_rejected,
                "DeadlineMisses": self.deadline_misses}

    def info_signals(self, mux: int) -> dict[str, Any]:
        if mux == 0:
            return {"UptimeS": self.uptime_s, "Holds": self.holds}
        if mux == 1:
            return {"SamplesRun": self.samples_run & 0xFFFFFFFF,
                    "DeadlineMisses": self.deadline_misses}
        if mux == 2:
            return {"E2ERejected": self.rx.total_rejected,
                    "SampleTimeouts": self.sample_timeouts,
                    "SendErrors": sum(self.send_errors.values())}
        return {"GainsId": int(self.ctl.g.id, 16)}

    def _periodic(self, now: float) -> None:
        """Heartbeat and info at their DBC cycle, by the clock: they also go out while no
        samples come; the watchdog ping while the loop keeps its deadlines."""
        if now - self._hb_last >= self.status_cycle_s:
            self._hb_last = now
            self.heartbeat()
            self.info()
        if self.notify is not None and now - self._wd_last >= self.watchdog_interval:
            s0, m0 = self._wd_mark
            ds, dm = self.samples_run - s0, self.deadline_misses - m0
            self._wd_mark = (self.samples_run, self.deadline_misses)
            self._wd_last = now
            # kept its deadlines: at most 1 in 10 samples of this interval missed (a rare
            # miss is counted and reported, not a reason to restart the controller)
            if dm * 10 <= max(ds, 1):
                self.notify("WATCHDOG=1")
                self.watchdog_pings += 1

    # -- gain swap -------------------------------------------------------------------------
    def request_swap(self, gains: Any, source: str, timeout_s: float = 5.0) -> int:
        """From the gain server's thread: swap at the loop's next sample boundary; return
        the first sample decided with ``gains`` (-1 if the loop did not take it). Raises
        GainError if the loop could not adopt the set (the running set stays)."""
        done = threading.Event()
        job: list[Any] = [gains, source, done, -1, None]
        self._swap = job
        if not done.wait(timeout_s):
            with self._swap_lock:
                if self._swap is job:  # never taken: withdraw it
                    self._swap = None
                    return -1
            done.wait()  # taken just now: the loop is swapping
        if job[4] is not None:
            raise GainError(f"the loop could not adopt set {gains.id}: {job[4]}")
        return int(job[3])

    def _apply_swap(self, k_first: int) -> None:
        with self._swap_lock:
            job, self._swap = self._swap, None
        if job is None:
            return
        gains, source, done = job[:3]
        old = self.ctl.g.id
        try:
            u_old, u_new = self.ctl.adopt(gains)
        except Exception as exc:  # noqa: BLE001 - the loop goes on with the running set
            job[4] = f"{type(exc).__name__}: {exc}"
            log.warning("sample %d: gain set %s not adopted (%s); %s stays", k_first,
                        gains.id, job[4], old)
            done.set()
            return
        self.gain_switches.append({"sample": k_first, "id": gains.id, "previous": old,
                                   "source": source,
                                   "bump": float(np.abs(u_new - u_old).max())})
        job[3] = k_first
        done.set()

    # -- frames in -----------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> None:
        self._t_frame = time.perf_counter()  # the controller's time starts at the frame
        if self.recorder:
            self.recorder.on_message_received(msg)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if msg.arbitration_id == proto.GAIN_REQ and self.gain_inbox is not None:
            self.gain_inbox(msg)
            return
        d = self.rx.accept(msg)
        if d is None:
            if self.rx.failed in proto.E2E_FAILURES:
                self._handle(self.asm.e2e_failure())
            return
        self._last_rx = time.monotonic()
        self._handle(self.asm.frame(d, received_age(msg)))

    def _handle(self, events: list[A.Event]) -> None:
        """What the assembler found, as actions."""
        for e in events:
            if isinstance(e, A.Complete):
                self.on_sample(e.k, e.frames, e.consecutive, e.age_s, self._t_frame)
            elif isinstance(e, A.GiveUp):
                self._idle(e.k + 1)
            elif isinstance(e, A.Reject):
                self.rx.reject(e.kind, e.detail)
            elif isinstance(e, A.Hold):
                self._hold(e.reason)
            elif isinstance(e, A.Resync):
                log.info("sample %d: stream began again at sample %d", e.last, e.tag)

    @property
    def resyncs(self) -> int:
        return self.asm.resyncs

    def _on_silence(self) -> None:
        """No sample for the sample timeout: hold, in whatever state, and re-learn the E2E
        counters from the next frames (a restarted peer counts from 0)."""
        self.asm.silence()
        self.rx.last_counter.clear()
        self._hold(Reason.sample_timeout)

    # -- a sample --------------------------------------------------------------------------
    def _rig_applied(self, k: int, pos: dict[str, Any], consecutive: bool) -> None:
        """The rig's report of what it applied at sample k (in the POSITION frame of k + 1):
        counted by source; the law follows it (``Controller.applied``); an idled sample
        of this run (no valid command or plan at the rig) is a deadline miss, and too many
        of them in the last 50 samples hold the controller (``rig_idled``)."""
        source = proto.SOURCE_NAME.get(int(pos["AppliedSource"]), "none")
        self.applied_sources[source] += 1
        if source == "none":
            return
        if consecutive and self.state == State.RUN:
            self.ctl.applied(k, (proto.WIRE_MODE[int(pos["AppliedPiston"])],
                                 proto.WIRE_MODE[int(pos["AppliedRod"])]))
        if source == "idled" and self.state == State.RUN and k >= self._run_from:
            # a sample this run commanded (with its plan) that the rig had nothing for;
            # idled samples of a hold, or before this run's first command, are not misses
            self.deadline_misses += 1
            self.idled_samples.append(k)
            if len(self.miss_samples) < 100:
                self.miss_samples.append(k)
            recent = sum(1 for i in self.idled_samples if i > k - 50 and i >= self._run_from)
            if recent >= self.idled_hold and self.state == State.RUN:
                self._hold(Reason.rig_idled)

    def _decide(self, s: Sample, t_in: float | None = None) -> None:
        """Run the law on sample s, send the command for s.k + 1, book the tracking (and
        the parts of the controller's time since ``t_in``, perf_counter s). A law that
        refused (a non-finite value) has decided idle: hold, with its reason."""
        tp = self._t_phase
        tp[0] = time.perf_counter()
        if self.timing_floor:
            tp[1] = tp[2] = tp[0]
            self._idle(s.k + 1)
            self._book_phases(t_in)
            self.samples_run += 1
            return
        d = self.ctl.step(s)
        tp[1] = time.perf_counter()
        if d.fault:
            self._idle(d.k)
            self._hold(d.fault)
            return
        plan = self.ctl.plan(self.plan_horizon)
        tp[2] = time.perf_counter()
        self._cmd(d.k, [d.mode_piston, *(m[0] for m in plan)],
                  [d.mode_rod, *(m[1] for m in plan)])
        self._book_phases(t_in)
        # what follows is after the command: what the next plan needs of k alone, the
        # log frame and the books
        self.ctl.prefetch(d.k + self.plan_horizon)
        r = self.ctl.r
        if d.k % self.log_every == 0:
            self.send(self.codec.ctrl_log(d.k, d.u_piston, d.u_rod, r,
                                          float(self.ctl.x_hat[2]) * self.ctl.g.norm[2]))
        self.samples_run += 1
        self.errors.append(s.position_m - r)
        self.pressure_errors.append(s.pressure_rod_pa - self.ctl.p_rod_ref)
        self.decisions.append((d.k, d.mode_piston, d.mode_rod))

    def _book_phases(self, t_in: float | None) -> None:
        """The parts of a decided sample's time (``PHASES``), us, from ``t_in`` on."""
        tp = self._t_phase
        if t_in is not None and self._t_out:
            self.phase_us.append(((tp[0] - t_in) * 1e6, (tp[1] - tp[0]) * 1e6,
                                  (tp[2] - tp[1]) * 1e6, (tp[3] - tp[2]) * 1e6,
                                  (self._t_out - tp[3]) * 1e6))

    def _catch_up(self, s: Sample) -> None:
        """A sample that came out of the queue after the next one was due (the loop was
        away, shorter than the plans reach): the law steps on it, so the estimate and
        the modulators follow what the rig measured and applied, but no command goes: the
        rig is on the plan for sample s.k + 1 already."""
        self.caught_up += 1
        if self.timing_floor:
            return  # no law to keep up to date
        d = self.ctl.step(s)
        if d.fault:
            self._hold(d.fault)
            return
        self.samples_run += 1
        self.errors.append(s.position_m - self.ctl.r)
        self.pressure_errors.append(s.pressure_rod_pa - self.ctl.p_rod_ref)

    def on_sample(self, k: int, f: dict[int, proto.Decoded], consecutive: bool = True,
                  age_s: float = 0.0, t_in: float | None = None) -> None:
        """Sample k complete (its last frame received ``age_s`` ago, taken in at
        ``t_in``, perf_counter s): decide and command sample k + 1 with its plan; or catch
        up on it, when the next sample was out already (``age_s`` over a sample period).
        The controller's time is from ``t_in`` to the command out."""
        if t_in is None:
            t_in = time.perf_counter()
        self._t_out = 0.0
        self._last_sample_t = time.monotonic() - age_s
        p = f[proto.PRESSURE].signals
        pos = f[proto.POSITION].signals
        s = Sample(k, p["PressurePiston"] * 1e5, p["PressureRod"] * 1e5, pos["Position"] * 1e-3)
        self._rig_applied(k - 1, pos, consecutive)
        if not consecutive:
            self._hold(Reason.out_of_order)
        if self._swap is not None:  # the sample boundary: the decision for k+1 on is new
            self._apply_swap(k + 1)
        behind = self.realtime and age_s > self.ts
        if behind and self.state == State.RUN:
            self._catch_up(s)
        elif behind:
            pass  # holding: a sample this old is no ground to resume on, nor to command
        elif self.state == State.RUN:
            self._decide(s, t_in)
        else:
            self.good_run += 1
            if self.good_run >= self.resume_samples:
                self.ctl.reset(s)  # estimate from this sample, bumpless integral states
                self._set(State.RUN, Reason.none, k)
                self._decide(s, t_in)
                if len(self.resume_u) < 1000:  # the first command of each resume: ~0
                    self.resume_u.append(max(abs(self.ctl.u[0]), abs(self.ctl.u[1])))
            else:
                self._idle(k + 1)
        if not self._t_out:
            return  # caught up on, or given up: no command from this sample
        dt = (self._t_out - t_in) * 1e6
        self.compute_us.append(dt)
        if dt > (self.ts - self.valve_margin_s) * 1e6:
            # the loop's own time over the sample's budget: the rig then applies the plan
            # (or idles, which its report says: a deadline miss)
            self.compute_overruns += 1

    # -- lifecycle ---------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Run the control law and the codec once on a made-up sample, then reset: the
        first call of each pays for lazy initialisation (LAPACK, caches), which must not
        land on the first real deadline."""
        s = Sample(0, 40e5, 40e5, 0.1)
        self.ctl.reset(s)
        for k in range(3):
            self.ctl.step(Sample(k, 40e5, 40e5, 0.1))
        self.ctl.plan(self.plan_horizon)
        self.codec.decode(self.codec.valve_cmd(1, [IDLE] * self.plan_horizon,
                                               [IDLE] * self.plan_horizon, 0))
        self.ctl.reset()

    def on_ready(self) -> None:
        self._set(State.READY, Reason.waiting_for_stream, -1)
        if self.service is not None:
            self.service.start(self.bus)
        if self.notify is not None:
            self.notify("READY=1")
            self.notify(f"STATUS=READY, gains {self.ctl.g.id}")

    def on_stop(self) -> None:
        if self.service is not None:
            self.service.stop()
        if self.notify is not None:
            self.notify("STOPPING=1")
        self._set(self.state, Reason.shutdown, self.k_last)
        if self.recorder:
            self.recorder.stop()

    def loop(self) -> None:
        t_start = time.monotonic()
        while not self._stop:
            now = time.monotonic()
            if self.duration is not None and now - t_start > self.duration:
                return
            if (self.end_after_silence is not None and self.k_last >= 0
                    and now - self._last_rx > self.end_after_silence):
                return
            wait = WAKE_S  # heartbeat and watchdog keep their cycle while no frames come
            if self._last_sample_t is not None and not self.asm.silent:
                due = self._last_sample_t + self.timeout_s
                if now > due:
                    # the timeout passed; but this loop may have been away (a stall): the
                    # frames it received before the timeout come first, by their receive
                    # times. Silence is no sample *received* within the timeout.
                    if self.queued():
                        msg = self.receive(0.0)
                        if msg is None:
                            continue  # a frame the filters dropped: look again
                        if now - received_age(msg) > due:
                            self._on_silence()  # received after the timeout
                        self.on_frame(msg)
                        continue
                    self._on_silence()
                    continue
                wait = min(wait, due - now)  # wake exactly at the timeout
                if self.spin_s:
                    poll_from = self._last_sample_t + self.ts - self.spin_s
                    wait = 0.0 if now >= poll_from else min(wait, poll_from - now)
            if self._swap is not None and self.state != State.RUN:
                self._apply_swap(self.k_last + 1)  # no decisions running: swap now
            self._periodic(now)
            msg = self.receive(wait)
            if msg is not None:
                self.on_frame(msg)
            elif not wait:
                self.spins += 1

    def summary(self) -> dict[str, Any]:
        e = np.asarray(self.errors)
        pe = np.asarray(self.pressure_errors)
        return {
            "node": "controller", "gains_id": self.ctl.g.id, "state": self.state.name,
            "samples_run": self.samples_run, "last_sample": self.k_last,
            "deadline_misses": self.deadline_misses, "miss_samples": self.miss_samples,
            "rejected_frames": dict(self.rx.rejected), "error_frames": self.error_frames,
            "send_errors": dict(self.send_errors), "tx_retries": self.tx_retries,
            "transitions": list(self.transitions),
            "transition_t": list(self.transition_t), "resyncs": self.resyncs,
            "rms_position_error_m": float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan,
            "max_position_error_m": float(np.abs(e).max()) if e.size else math.nan,
            "max_pressure_error_bar": float(np.abs(pe).max() / 1e5) if pe.size else math.nan,
            "compute_us": percentiles(self.compute_us),
            "compute_phases_us": {name: percentiles([p[j] for p in self.phase_us])
                                  for j, name in enumerate(PHASES)},
            "first_run_sample": self.first_run_sample,
            "gain_switches": self.gain_switches, "holds": self.holds,
            "resume_u_max": max(self.resume_u, default=0.0), "resumes": len(self.resume_u),
            "applied_sources": dict(self.applied_sources),
            "compute_overruns": self.compute_overruns, "plan_horizon": self.plan_horizon,
            "caught_up": self.caught_up, "spins": self.spins,
            "timing_floor": self.timing_floor,
            "sample_timeouts": self.sample_timeouts, "watchdog_pings": self.watchdog_pings,
            "gain_service": self.service.info() if self.service is not None else None,
        }
