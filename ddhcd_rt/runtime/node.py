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
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from ddhcd_rt.config.params import Hil
from ddhcd_rt.control.law import Controller, Sample
from ddhcd_rt.core.stats import percentiles
from ddhcd_rt.core.timing import BANK_NAMES, IDLE
from ddhcd_rt.runtime import assembly as A
from ddhcd_rt.runtime.books import Books, LoopClock, Watchdog, recorder
from ddhcd_rt.runtime.summary import ControllerSummary
from ddhcd_rt.runtime.supervisor import TRANSITIONS, Action, Supervisor, Transition
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import received_age
from ddhcd_rt.wire.node import Node
from ddhcd_rt.wire.protocol import Codec, Reason, State

if TYPE_CHECKING:
    from ddhcd_rt.runtime.gain_server import GainServer

log = logging.getLogger(__name__)

SPONTANEOUS = 8      # transitions a loop turn sends CTRL_STATUS for (more: the newest)
WAKE_S = 0.05       # the loop wakes at least this often (heartbeat, watchdog)


#: the parts of the controller's time of a decided sample (``compute_phases_us``)
PHASES = ("take_in", "law_step", "plan", "encode", "send")


#: the health monitor's batch runs only on a sample whose command went out within this
#: share of the sample period since the sample came in, and the monitor not at all on one
#: whose command went out after HEALTH_SKIP of it
HEALTH_SLACK, HEALTH_SKIP = 0.4, 0.6


class ControllerNode(Node):
    """The controller on one bus: ``hil`` gives the loop's timing (the plans' reach, the
    valve margin, the resume and idled-hold rules); ``timeout_samples`` overrides its
    sample timeout (a lock-step rig's is longer). ``gain_service``: the service that
    takes uploads (started and stopped with the loop; fed GAIN_REQ frames by this loop
    when it has no socket of its own), handing sets over through ``swaps``."""

    status_id, info_id = proto.CTRL_STATUS, proto.CTRL_INFO

    def __init__(self, controller: Controller, bus: can.BusABC | Callable[[], can.BusABC],
                 *, hil: Hil, sample_period_s: float, duration_s: float | None = None,
                 timeout_samples: float | None = None,
                 end_after_silence_s: float | None = None, record: str | None = None,
                 codec: Codec | None = None, notify: Callable[[str], None] | None = None,
                 watchdog_interval_s: float = 0.5, ready_fd: int | None = None,
                 realtime: bool = True, timing_floor: bool = False,
                 gain_service: GainServer | None = None,
                 swaps: GainSwaps | None = None, health: Any = None) -> None:
        super().__init__(bus, accept_ids=proto.RIG_TO_CTRL, codec=codec, ready_fd=ready_fd)
        self.ctl = controller
        self.ts = sample_period_s
        self.hil = hil
        self.sup = Supervisor(hil.resume_samples, hil.idled_hold, self._on_transition)
        self.swaps = swaps or GainSwaps()
        self.service = gain_service
        # a diagnostic: the law left out, every sample commanded idle (the load holds), so
        # the controller's time and the command latency are what the rest of the path,
        # the bus and the platform give (``ddhcd loopback --timing-floor``)
        self.timing_floor = timing_floor
        self.duration = duration_s
        self.end_after_silence = end_after_silence_s
        self.timeout_s = (hil.sample_timeout_samples if timeout_samples is None
                          else timeout_samples) * sample_period_s
        self.log_every = self.codec.every_samples(proto.CTRL_LOG, sample_period_s)
        # frames older than the plans reach are never used; younger late ones are caught
        # up on (the law steps, no command: the rig is on the plan). A rig in lock-step
        # has no deadlines: nothing is too old then.
        self.realtime = realtime
        self.asm = A.SampleAssembler(max(self.timeout_s, hil.plan_horizon * sample_period_s)
                                     if realtime else math.inf)
        self.recorder = recorder(record) if record else None
        # an MF4 recording writes its batches in the slack after a command
        self._flush_due = getattr(self.recorder, "flush_due", None)
        self.status_cycle_s = self.codec.cycle_s(proto.CTRL_STATUS)
        #: transitions whose CTRL_STATUS is still to go (state, reason), oldest first
        self._spontaneous: deque[tuple[State, Reason]] = deque(maxlen=SPONTANEOUS)
        self.notify = notify
        self.watchdog = Watchdog(watchdog_interval_s)
        self.books = Books()
        self.transition_t: deque[float] = deque(maxlen=TRANSITIONS)  # monotonic s of each
        self._clock = LoopClock()
        # the chamber health monitor (control.guard.ChamberGuard; None: none), a sample
        # behind: what the rig applied at k comes with sample k + 1
        self.health = health
        self._hprev: Sample | None = None
        self._applied_at: tuple[int, tuple[int, int]] = (-1, (IDLE, IDLE))
        self._acc: tuple[int, tuple[float, float]] | None = None   # (SampleLow, Pa)

    # -- state ---------------------------------------------------------------------------
    @property
    def k_last(self) -> int:
        """The last sample completed or given up (full index)."""
        return self.asm.k_last

    @property
    def state(self) -> State:
        return self.sup.state

    @property
    def reason(self) -> Reason:
        return self.sup.reason

    def _on_transition(self, t: Transition) -> None:
        self.transition_t.append(time.monotonic())
        # CTRL_STATUS also goes out on every change of state or reason, after the
        # sample's command (``_periodic``): a recording then has each HOLD at its
        # sample, not only what the 100 ms heartbeat happened to catch
        self._spontaneous.append((t.state, t.reason))
        log.info("sample %d: %s -> %s (%s)", t.sample, t.previous.name, t.state.name,
                 t.reason.name)

    def _hold(self, reason: Reason | str) -> None:
        self.sup.hold(reason, self.k_last)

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
        clk = self._clock
        t = clk.last_sample_t or time.monotonic()
        msg = self.codec.valve_cmd(k, modes_p, modes_r, c)
        clk.phase[3] = time.perf_counter()
        # a rig in lock-step waits for the command: a full queue is retried for a period
        # from now, whatever the sample's age (on a slow host the age alone had used the
        # time up, and each command met a full queue once and was given up)
        deadline = (t + self.ts - self.hil.valve_margin_s if self.realtime
                    else time.monotonic() + self.ts)
        self.send(msg, deadline=deadline)
        clk.t_out = time.perf_counter()  # the command is out: the controller's time ends
        if self._flush_due is not None:
            self._flush_due()

    def _idle(self, k: int) -> None:
        """Idle for sample k and, as its plan, for the samples after it (the horizon): a
        rig that misses the next command keeps every chamber idle by the plan, as this
        controller asked, rather than for want of one."""
        idle = [IDLE] * self.hil.plan_horizon
        self._cmd(k, idle, idle)

    def status_signals(self) -> dict[str, Any]:
        # the counters held at their 16-bit fields (a flood of foreign frames outgrows
        # one within minutes); the INFO groups and the summary keep the full counts
        return {"State": int(self.state), "Reason": int(self.reason),
                "GainsId": int(self.ctl.g.id[:2], 16),
                **self.codec.saturate(self.status_id, {
                    "Rejected": self.rx.total_rejected,
                    "DeadlineMisses": self.sup.deadline_misses})}

    def info_signals(self, mux: int) -> dict[str, Any]:
        if mux == 0:
            return {"UptimeS": self.uptime_s, "Holds": self.sup.holds}
        if mux == 1:
            return {"SamplesRun": self.books.samples_run & 0xFFFFFFFF,
                    "DeadlineMisses": self.sup.deadline_misses}
        if mux == 2:
            return {"E2ERejected": self.rx.total_rejected,
                    "SampleTimeouts": self.sup.sample_timeouts,
                    "SendErrors": sum(self.send_errors.values())}
        if mux == 7:   # the chamber health monitor's failed chambers, a bit each
            masks = self.health.failed_masks() if self.health is not None else (0, 0)
            return {"FailedPiston": masks[0], "FailedRod": masks[1]}
        return {"GainsId": int(self.ctl.g.id, 16)}

    def _periodic(self, now: float) -> None:
        """CTRL_STATUS for each transition since the last turn; heartbeat and info at
        their DBC cycle, by the clock: they also go out while no samples come; the
        watchdog ping while the loop keeps its deadlines."""
        clk = self._clock
        while self._spontaneous:
            state, reason = self._spontaneous.popleft()
            self.heartbeat(dict(self.status_signals(), State=int(state), Reason=int(reason)))
        if now - clk.hb_last >= self.status_cycle_s:
            clk.hb_last = now
            self.heartbeat()
            self.info()
        if self.notify is not None and self.watchdog.due(now, self.books.samples_run,
                                                         self.sup.deadline_misses):
            self.notify("WATCHDOG=1")

    # -- gain swap -------------------------------------------------------------------------
    def _apply_swap(self, k_first: int) -> None:
        """Adopt the pending gain set, if any, for the decisions from sample ``k_first``."""
        req = self.swaps.take()
        if req is None:
            return
        old = self.ctl.g.id
        try:
            u_old, u_new = self.ctl.adopt(req.gains)
        except Exception as exc:  # noqa: BLE001 - the loop goes on with the running set
            err = f"{type(exc).__name__}: {exc}"
            log.warning("sample %d: gain set %s not adopted (%s); %s stays", k_first,
                        req.gains.id, err, old)
            self.swaps.failed(req, err)
            return
        self.swaps.adopted(req, k_first, old, float(np.abs(u_new - u_old).max()))

    # -- frames in -----------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> None:
        self._clock.t_frame = time.perf_counter()  # the controller's time starts here
        if self.recorder:
            self.recorder.on_message_received(msg)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if msg.arbitration_id == proto.GAIN_REQ and self.service is not None \
                and self.service.shared:
            self.service.feed(msg)
            return
        d = self.rx.accept(msg)
        if d is None:
            if self.rx.failed in proto.E2E_FAILURES:
                self._handle(self.asm.e2e_failure())
            return
        self._clock.last_rx = time.monotonic()
        if d.frame_id == proto.ACCUMULATOR:   # the health monitor's accumulator reading
            a = d.signals
            self._acc = (int(a["SampleLow"]), (a["AccPressurePiston"] * 1e5,
                                               a["AccPressureRod"] * 1e5))
            return
        self._handle(self.asm.frame(d, received_age(msg)))

    def _handle(self, events: list[A.Event]) -> None:
        """What the assembler found, as actions."""
        for e in events:
            if isinstance(e, A.Complete):
                if e.stale:
                    self._on_stale(e.k, e.frames, e.consecutive)
                else:
                    self.on_sample(e.k, e.frames, e.consecutive, e.age_s,
                                   self._clock.t_frame)
            elif isinstance(e, A.GiveUp):
                self._idle(e.k + 1)
            elif isinstance(e, A.Reject):
                self.rx.reject(e.kind, e.detail)
            elif isinstance(e, A.Hold):
                self._hold(e.reason)
            elif isinstance(e, A.Resync):
                log.info("sample %d: stream began again at sample %d", e.last, e.tag)

    def _on_silence(self) -> None:
        """No sample for the sample timeout: hold, in whatever state, and re-learn the E2E
        counters from the next frames (a restarted peer counts from 0)."""
        self.asm.silence()
        self.rx.last_counter.clear()
        self._hold(Reason.sample_timeout)

    # -- a sample --------------------------------------------------------------------------
    def _rig_applied(self, k: int, pos: dict[str, Any], consecutive: bool) -> None:
        """The rig's report of what it applied at sample k (in the POSITION frame of k + 1):
        counted by source; the law follows it (``Controller.applied``) when the supervisor
        says so; an idled sample of this run is a deadline miss (``Supervisor``)."""
        source = proto.SOURCE_NAME.get(int(pos["AppliedSource"]), "none")
        self.books.applied_sources[source] += 1
        modes = (proto.WIRE_MODE[int(pos["AppliedPiston"])],
                 proto.WIRE_MODE[int(pos["AppliedRod"])])
        self._applied_at = (k, modes)
        if self.sup.rig_applied(k, source, consecutive):
            self.ctl.applied(k, modes)   # (in a hold too: the law tracks it, ``_track``)

    def _decide(self, s: Sample, t_in: float | None = None) -> None:
        """Run the law on sample s, send the command for s.k + 1, book the tracking (and
        the parts of the controller's time since ``t_in``, perf_counter s). A law that
        refused (a non-finite value) has decided idle: hold, with its reason."""
        tp, b, horizon = self._clock.phase, self.books, self.hil.plan_horizon
        tp[0] = time.perf_counter()
        if self.timing_floor:
            tp[1] = tp[2] = tp[0]
            self._idle(s.k + 1)
            self._book_phases(t_in)
            b.samples_run += 1
            return
        d = self.ctl.step(s)
        tp[1] = time.perf_counter()
        if d.fault:
            self._idle(d.k)
            self._hold(d.fault)
            return
        plan = self.ctl.plan(horizon)
        tp[2] = time.perf_counter()
        self._cmd(d.k, [d.mode_piston, *(m[0] for m in plan)],
                  [d.mode_rod, *(m[1] for m in plan)])
        self._book_phases(t_in)
        # what follows is after the command: what the next plan needs of k alone, the
        # log frame and the books
        self.ctl.prefetch(d.k + horizon)
        r = self.ctl.r
        if d.k % self.log_every == 0:
            self.send(self.codec.ctrl_log(d.k, d.u_piston, d.u_rod, r,
                                          float(self.ctl.x_hat[2]) * self.ctl.g.norm[2]))
        b.book_run(s, r, self.ctl.rod_reference_pa(s.k))
        b.decisions.append((d.k, d.mode_piston, d.mode_rod))
        if self.health is not None:
            self._health_step(s)

    def _health_step(self, s: Sample) -> None:
        """The chamber health monitor on the sample before s (what the rig applied there
        has come with s), after the command; a chamber it declares failed (or recovered)
        is logged, and isolated by the monitor's controller."""
        t0 = time.perf_counter()
        prev, self._hprev = self._hprev, s
        k_app, modes = self._applied_at
        if prev is None or prev.k != s.k - 1 or k_app != prev.k:
            return
        # a rig in lock-step waits for the command: no sample is behind then
        age = time.monotonic() - self._clock.last_sample_t if self.realtime else 0.0
        if age > HEALTH_SKIP * self.ts:
            # the loop is behind: the monitor gives this sample up (the strokes under way
            # are then not attributed: a gap, ChamberHealth.update) rather than the next
            # sample its time
            self.books.health_skipped += 1
            self._hprev = None
            return
        acc = self._acc
        reading = acc[1] if acc is not None and acc[0] == prev.k & 0xFF else None
        # the monitor's batch (its matrices) waits for a sample with time to spare: not
        # when this one came in late in its period
        for e in self.health.after_step(prev.k, prev.pressure_piston_pa,
                                        prev.pressure_rod_pa, prev.position_m, modes,
                                        reading, defer=age > HEALTH_SLACK * self.ts):
            log.warning("chamber %s:%d %s at sample %d: %s", BANK_NAMES[e.bank], e.index,
                        "recovered" if e.recovered else "failed", e.sample, e.reason)
        self.books.health_us.append((time.perf_counter() - t0) * 1e6)

    def _book_phases(self, t_in: float | None) -> None:
        """The parts of a decided sample's time (``PHASES``), us, from ``t_in`` on."""
        tp, t_out = self._clock.phase, self._clock.t_out
        if t_in is not None and t_out:
            self.books.phase_us.append(((tp[0] - t_in) * 1e6, (tp[1] - tp[0]) * 1e6,
                                        (tp[2] - tp[1]) * 1e6, (tp[3] - tp[2]) * 1e6,
                                        (t_out - tp[3]) * 1e6))

    def _catch_up(self, s: Sample) -> None:
        """A sample that came out of the queue after the next one was due (the loop was
        away, shorter than the plans reach): the law steps on it, so the estimate and
        the modulators follow what the rig measured and applied, but no command goes: the
        rig is on the plan for sample s.k + 1 already."""
        self.books.caught_up += 1
        if self.timing_floor:
            return  # no law to keep up to date
        d = self.ctl.step(s)
        if d.fault:
            self._hold(d.fault)
            return
        self.books.book_run(s, self.ctl.r, self.ctl.rod_reference_pa(s.k))

    def _track(self, s: Sample) -> None:
        """A sample while the drive holds (after the idle command is out): the law
        tracks it (``Controller.track``: the estimate follows, the integral states and the
        modulators stay) if it has stepped on the sample before, so that the resume goes
        on from there instead of a reset."""
        if not self.timing_floor and self.ctl.k == s.k - 1 and self.ctl.track(s):
            self.books.tracked += 1

    def _bridge(self, k: int) -> None:
        """Samples missing before sample k (given up, lost) fewer than the plans
        reach: the law tracks each on its model's prediction, so that its state stays
        one to resume from. A longer gap is beyond the plans: the resume resets."""
        ctl = self.ctl
        gap = k - ctl.k - 1
        if self.timing_floor or ctl.k < 0 or not 0 < gap < self.hil.plan_horizon:
            return
        for _ in range(gap):
            if not ctl.track():
                return
            self.books.tracked += 1

    def _on_stale(self, k: int, f: dict[int, proto.Decoded], consecutive: bool) -> None:
        """Sample k complete, but of frames older than the plans reach (the loop was away
        longer; the node holds, ``late_sample``): never decided on, and no ground to
        resume on, but a measurement of the rig all the same: the law tracks it (and
        what the rig applied), so that the hold's resume finds its state whole."""
        s = self._sample(k, f)
        self._bridge(k)
        self._rig_applied(k - 1, f[proto.POSITION].signals, consecutive)
        self._track(s)

    @staticmethod
    def _sample(k: int, f: dict[int, proto.Decoded]) -> Sample:
        """The law's measurement of sample k from its frames (SI units)."""
        p = f[proto.PRESSURE].signals
        return Sample(k, p["PressurePiston"] * 1e5, p["PressureRod"] * 1e5,
                      f[proto.POSITION].signals["Position"] * 1e-3)

    def on_sample(self, k: int, f: dict[int, proto.Decoded], consecutive: bool = True,
                  age_s: float = 0.0, t_in: float | None = None) -> None:
        """Sample k complete (its last frame received ``age_s`` ago, taken in at
        ``t_in``, perf_counter s): what the supervisor says: decide and command sample
        k + 1 with its plan; catch up on it (the next sample was out already: ``age_s``
        over a sample period); or idle. The controller's time is from ``t_in`` to the
        command out."""
        if t_in is None:
            t_in = time.perf_counter()
        clk = self._clock
        clk.t_out = 0.0
        clk.last_sample_t = time.monotonic() - age_s
        pos = f[proto.POSITION].signals
        s = self._sample(k, f)
        self._bridge(k)
        self._rig_applied(k - 1, pos, consecutive)
        if self.swaps.pending:  # the sample boundary: the decision for k+1 on is new
            self._apply_swap(k + 1)
        action = self.sup.sample(k, consecutive, behind=self.realtime and age_s > self.ts)
        if action is Action.DECIDE:
            self._decide(s, t_in)
        elif action is Action.CATCH_UP:
            self._catch_up(s)
        elif action is Action.RESUME:
            if self.ctl.resume(s):   # from the state the law tracked through the hold
                self.books.resumes_warm += 1
            else:
                self.ctl.reset(s)  # estimate from this sample, bumpless integral states
            self._decide(s, t_in)
            if len(self.books.resume_u) < 1000:  # the first command of each resume: ~0
                self.books.resume_u.append(max(abs(self.ctl.u[0]), abs(self.ctl.u[1])))
        elif action is Action.IDLE:
            self._idle(k + 1)
            self._track(s)
        elif action is Action.NONE:
            self._track(s)
        if not clk.t_out:
            return  # caught up on, or given up: no command from this sample
        dt = (clk.t_out - t_in) * 1e6
        self.books.compute_us.append(dt)
        if dt > (self.ts - self.hil.valve_margin_s) * 1e6:
            # the loop's own time over the sample's budget: the rig then applies the plan
            # (or idles, which its report says: a deadline miss)
            self.books.compute_overruns += 1

    # -- lifecycle ---------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Run the control law and the codec once on a made-up sample, then reset: the
        first call of each pays for lazy initialisation (LAPACK, caches), which must not
        land on the first real deadline."""
        s = Sample(0, 45e5, 45e5, 0.1)
        self.ctl.reset(s)
        for k in range(3):
            self.ctl.step(Sample(k, 45e5, 45e5, 0.1))
        horizon = self.hil.plan_horizon
        self.ctl.plan(horizon)
        self.codec.decode(self.codec.valve_cmd(1, [IDLE] * horizon, [IDLE] * horizon, 0))
        self.ctl.reset()

    def on_ready(self) -> None:
        self.books.loop_started()
        self.sup.ready()
        if self.service is not None:
            self.service.start(self.bus)
        if self.notify is not None:
            self.notify("READY=1")
            self.notify(f"STATUS=READY, gains {self.ctl.g.id}")

    def on_stop(self) -> None:
        self.books.loop_ended()
        if self.service is not None:
            self.service.stop()
        if self.notify is not None:
            self.notify("STOPPING=1")
        self.sup.shutdown(self.k_last)
        if self.recorder:
            self.recorder.stop()

    def loop(self) -> None:
        t_start = time.monotonic()
        clk, spin_s = self._clock, self.hil.spin_s
        while not self._stop:
            now = time.monotonic()
            if self.duration is not None and now - t_start > self.duration:
                return
            if (self.end_after_silence is not None and self.k_last >= 0
                    and now - clk.last_rx > self.end_after_silence):
                return
            wait = WAKE_S  # heartbeat and watchdog keep their cycle while no frames come
            if clk.last_sample_t is not None and not self.asm.silent:
                due = clk.last_sample_t + self.timeout_s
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
                if spin_s:
                    poll_from = clk.last_sample_t + self.ts - spin_s
                    wait = 0.0 if now >= poll_from else min(wait, poll_from - now)
            if self.swaps.pending and self.state != State.RUN:
                self._apply_swap(self.k_last + 1)  # no decisions running: swap now
            self._periodic(now)
            msg = self.receive(wait)
            if msg is not None:
                self.on_frame(msg)
            elif not wait:
                self.books.spins += 1

    def summary(self) -> ControllerSummary:
        b, sup = self.books, self.sup
        e = np.asarray(b.errors)
        pe = np.asarray(b.pressure_errors)
        return ControllerSummary(
            gains_id=self.ctl.g.id, state=self.state.name,
            samples_run=b.samples_run, last_sample=self.k_last,
            first_run_sample=sup.first_run_sample,
            deadline_misses=sup.deadline_misses, miss_samples=list(sup.miss_samples),
            holds=sup.holds, resumes=len(b.resume_u),
            resume_u_max=max(b.resume_u, default=0.0), sample_timeouts=sup.sample_timeouts,
            transitions=[(t.sample, t.state.name, t.reason.name) for t in sup.transitions],
            transition_t=list(self.transition_t), resyncs=self.asm.resyncs,
            caught_up=b.caught_up, tracked=b.tracked, resumes_warm=b.resumes_warm,
            rms_position_error_m=float(np.sqrt(np.mean(e ** 2))) if e.size else None,
            max_position_error_m=float(np.abs(e).max()) if e.size else None,
            max_pressure_error_bar=float(np.abs(pe).max() / 1e5) if pe.size else None,
            compute_us=percentiles(b.compute_us),
            compute_phases_us={name: percentiles([p[j] for p in b.phase_us])
                               for j, name in enumerate(PHASES)},
            compute_overruns=b.compute_overruns,
            applied_sources=dict(b.applied_sources),
            rejected_frames=dict(self.rx.rejected), error_frames=self.error_frames,
            send_errors=dict(self.send_errors), tx_retries=self.tx_retries,
            gain_switches=list(self.swaps.switches),
            gain_service=self.service.info() if self.service is not None else None,
            plan_horizon=self.hil.plan_horizon, spins=b.spins,
            timing_floor=self.timing_floor, law=self.ctl.law,
            watchdog_pings=self.watchdog.pings,
            chambers_failed=self.health.failed if self.health is not None else [],
            health=self.health.mode if self.health is not None else "off",
            chamber_fractions=(self.health.health.fractions() if self.health is not None
                               else {}),
            health_us=percentiles(b.health_us), health_skipped=b.health_skipped,
            steal_share=b.steal_share)
