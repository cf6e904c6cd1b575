"""The controller as a CAN node: frames in -> sample assembly and checks -> control law ->
command frame out, once per sample (docs/protocol.md).

States: INIT (opening the bus, loading gains) -> READY (bus up, gains valid, waiting for a
consistent stream) -> RUN; HOLD (a sample missing, incomplete, out of order, failing E2E,
or received too long ago: all idle, the load holds) back to RUN after ``resume_samples``
consistent samples, with a bumpless restart; FAULT (unrecoverable). Every state change has
a reason, sent in the heartbeat and logged.
"""

from __future__ import annotations

import gc
import math
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from . import protocol as proto
from .bus import MalformedFrame, TxQueueFull, send_before
from .controller import Controller, Sample
from .errors import GainError
from .protocol import AliveCounters, Codec, E2EReceiver
from .rt import announce_ready
from .timing import IDLE, motor_slot

HISTORY = 1 << 20
TRANSITIONS = 5000  # the last ones, in the summary


class ControllerNode:
    def __init__(self, controller: Controller, bus: can.BusABC, *, sample_period_s: float,
                 n_chambers: int, duration_s: float | None = None,
                 resume_samples: int = 3, timeout_samples: float = 2.0,
                 valve_margin_s: float = 0.3e-3,
                 end_after_silence_s: float | None = None, record: str | None = None,
                 codec: Codec | None = None, log=print,
                 notify: Callable[[str], None] | None = None,
                 watchdog_interval_s: float = 0.5, ready_fd: int | None = None) -> None:
        self.ctl = controller
        self.bus = bus
        self.ts = sample_period_s
        self.n = n_chambers
        self.duration = duration_s
        self.resume_samples = resume_samples
        self.timeout_s = timeout_samples * sample_period_s
        self.valve_margin_s = valve_margin_s
        self.end_after_silence = end_after_silence_s
        self.ready_fd = ready_fd
        self.codec = codec or Codec()
        self.status_cycle_s = self.codec.cycle_s(proto.CTRL_STATUS)
        self.rx = E2EReceiver(self.codec, proto.RIG_TO_CTRL)
        self.state = "INIT"
        self.reason = "none"
        # the last TRANSITIONS state changes (sample, state, reason) and their monotonic
        # times (the fault runner measures detection latency with them); a service that
        # flaps for weeks keeps the recent ones
        self.transitions: deque[tuple[int, str, str]] = deque(maxlen=TRANSITIONS)
        self.transition_t: deque[float] = deque(maxlen=TRANSITIONS)
        self.first_run_sample: int | None = None
        self.log = log
        self.logger = can.Logger(record) if record else None
        self.parts: dict[int, dict[int, proto.Decoded]] = {}
        self.k_last = -1           # last sample processed (full index)
        self.k_tag_base = 0
        self.good_run = 0
        self.alive = AliveCounters()
        self.samples_run = 0
        self.deadline_misses = 0
        self.miss_samples: list[int] = []   # the first 100 samples that missed
        # per-sample records for the summary, bounded: a service runs for weeks (the last
        # HISTORY samples, 35 min at 2 ms)
        self.compute_us: deque[float] = deque(maxlen=HISTORY)
        self.errors: deque[float] = deque(maxlen=HISTORY)   # position error per RUN sample (m)
        self.pressure_errors: deque[float] = deque(maxlen=HISTORY)
        self.decisions: deque[tuple[int, int, int]] = deque(maxlen=HISTORY)
        self.error_frames = 0
        self.send_errors: Counter[str] = Counter()   # frames given up, by cause
        self.tx_retries = 0                           # ENOBUFS retries that then got through
        self._stop = False
        self.service = None            # the GainService, when uploads are served
        self.gain_switches: list[dict[str, Any]] = []
        self._swap: list[Any] | None = None   # [gain set, source, done event, sample]
        self._swap_lock = threading.Lock()
        self.notify = notify
        self.watchdog_interval = watchdog_interval_s
        self.watchdog_pings = 0
        self._wd_last = 0.0
        self._wd_mark = (0, 0)          # (samples, misses) at the last ping
        self.holds = 0
        self.resume_u: list[float] = []   # max |u| of the first decision of each RUN
        self.sample_timeouts = 0
        self._t_boot = time.monotonic()
        self._hb_last = 0.0
        self._info_mux = 0
        self.poison = False
        self._last_rx = time.monotonic()
        self._last_sample_t: float | None = None
        self._silent = False   # no sample for longer than the sample timeout
        self.resyncs = 0       # restarted streams followed (a rig that began again)

    # -- state ---------------------------------------------------------------------------
    def _set(self, state: str, reason: str, k: int) -> None:
        if state == "HOLD" and self.state != "HOLD":
            self.holds += 1
        if reason == "sample_timeout" and self.reason != "sample_timeout":
            self.sample_timeouts += 1
        if state == "RUN" and self.first_run_sample is None:
            self.first_run_sample = k
        if state != self.state or reason != self.reason:
            self.transitions.append((k, state, reason))
            self.transition_t.append(time.monotonic())
            self.log(f"ddhcd: sample {k}: {self.state} -> {state} ({reason})")
        self.state, self.reason = state, reason

    def stop(self, *_: Any) -> None:
        self._stop = True

    # -- frames --------------------------------------------------------------------------
    def _send(self, msg: can.Message, deadline: float | None = None) -> None:
        """Send; a full transmit queue is retried until ``deadline`` (monotonic s; default:
        one attempt). A frame that cannot go is counted and dropped: for a valve command
        the rig then idles that sample, the safe state. Any other send error is a bus that
        is down: HOLD (``bus_error``)."""
        msg.timestamp = time.time()
        try:
            self.tx_retries += send_before(self.bus, msg, deadline or 0.0)
        except TxQueueFull:
            self.send_errors["tx_queue_full"] += 1
            return
        except can.CanError as exc:
            # not a full queue: the bus is down (the socket reports it on whichever call
            # comes first, a send or a receive): hold, as a failed receive does
            self.send_errors[type(exc).__name__] += 1
            self._hold("bus_error")
            return
        if self.logger:
            self.logger.on_message_received(msg)

    def _cmd(self, k: int, ch_p: int, m_p: int, ch_r: int, m_r: int, u_p: float, u_r: float
             ) -> None:
        c = self.alive.next(proto.VALVE_CMD)
        # the command must be on the bus before the rig's latch: one sample period after
        # the measurement came, less the valve margin
        t = self._last_sample_t or time.monotonic()
        self._send(self.codec.valve_cmd(k, ch_p, m_p, ch_r, m_r, u_p, u_r, c),
                   deadline=t + self.ts - self.valve_margin_s)

    def _idle(self, k: int) -> None:
        ch = motor_slot(k, self.n)
        self._cmd(k, ch, IDLE, ch, IDLE, 0.0, 0.0)

    def heartbeat(self) -> None:
        c = self.alive.next(proto.CTRL_STATUS)
        gid = int(self.ctl.g.id[:2], 16)
        self._send(self.codec.encode(proto.CTRL_STATUS, {
            "State": proto.STATE[self.state], "Reason": proto.REASON[self.reason],
            "GainsId": gid, **self.codec.saturate(proto.CTRL_STATUS, {
                "Rejected": self.rx.total_rejected, "DeadlineMisses": self.deadline_misses})},
            c))

    def info(self) -> None:
        """One CTRL_INFO frame, the next multiplexed group (status and counters, rejected
        frames by class, for ``ddhcd status``; monitoring only, no decision depends on
        it)."""
        mux = self._info_mux
        self._info_mux = (mux + 1) % proto.INFO_GROUPS
        by_class = proto.reject_group(mux, self.rx.rejected)
        if by_class is not None:
            sig = by_class
        elif mux == 0:
            sig = {"UptimeS": int(time.monotonic() - self._t_boot), "Holds": self.holds}
        elif mux == 1:
            sig = {"SamplesRun": self.samples_run & 0xFFFFFFFF,
                   "DeadlineMisses": self.deadline_misses}
        elif mux == 2:
            sig = {"E2ERejected": self.rx.total_rejected, "SampleTimeouts": self.sample_timeouts,
                   "SendErrors": sum(self.send_errors.values())}
        else:
            sig = {"GainsId": int(self.ctl.g.id, 16)}
        self._send(self.codec.encode(proto.CTRL_INFO, {
            "Mux": mux, **self.codec.saturate(proto.CTRL_INFO, sig)}))

    def _periodic(self, now: float) -> None:
        """Heartbeat and info at their DBC cycle (GenMsgCycleTime), by the clock: they also
        go out while no samples come; the watchdog ping while the loop keeps its
        deadlines."""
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
        """From the gain service's thread: swap at the loop's next sample boundary; return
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
            self.log(f"ddhcd: sample {k_first}: gain set {gains.id} not adopted ({job[4]}); "
                     f"{old} stays")
            done.set()
            return
        self.gain_switches.append({"sample": k_first, "id": gains.id, "previous": old,
                                   "source": source,
                                   "bump": float(np.abs(u_new - u_old).max())})
        job[3] = k_first
        done.set()

    def _full_index(self, d: proto.Decoded) -> int:
        """Full sample index of a frame: SHAFT carries 16 bits, the others 8."""
        ref = self.k_last + 1
        if "Sample" in d.signals:
            tag, mod = int(d.signals["Sample"]), 0x10000
        else:
            tag, mod = int(d.signals["SampleLow"]), 0x100
        return ref + ((tag - ref + mod // 2) % mod) - mod // 2

    def on_frame(self, msg: can.Message) -> None:
        if self.logger:
            self.logger.on_message_received(msg)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        before = self.rx.total_rejected
        d = self.rx.accept(msg)
        if d is None:
            if self.rx.total_rejected > before and self.rx.last_kind in proto.E2E_FAILURES:
                # the sample this frame belonged to can no longer be trusted: give it up
                # now (idle for the next sample), or, if it had not begun, the next one seen
                self._hold("e2e_error")
                if self.parts:
                    for s in sorted(self.parts):
                        self._abandon(s)
                else:
                    self.poison = True
            return
        self._last_rx = time.monotonic()
        if d.frame_id not in proto.SAMPLE_FRAMES:
            return
        k = self._full_index(d)
        if self._silent and d.frame_id == proto.SHAFT and k <= self.k_last:
            # after a silence, a stream whose sample numbers went back: the rig began
            # again. Follow its numbering (SHAFT carries 16 bits of it), drop the rest.
            tag = int(d.signals["Sample"])
            self.log(f"ddhcd: sample {self.k_last}: stream began again at sample {tag}")
            self.resyncs += 1
            self.parts.clear()
            k = tag
            self.k_last = tag - 1
        age = time.time() - msg.timestamp if msg.timestamp else 0.0
        if age > self.timeout_s:
            # received longer ago than the sample timeout (the loop was stalled, frames
            # queued): a command from it would come too late; never decide on it
            self.parts.pop(k, None)
            self.k_last = max(self.k_last, k)
            self.rx.reject("stale", f"{d.name} for sample {k} received {age * 1e3:.1f} ms ago")
            self._hold("late_sample")
            return
        if self.poison and k > self.k_last:
            self.poison = False
            self._abandon(k)
        if k <= self.k_last:
            self.rx.reject("stale", f"{d.name} for sample {k}, already past {self.k_last}")
            return
        for older in [s for s in self.parts if s < k]:
            # a newer sample began while an older one is incomplete: never decide on it
            del self.parts[older]
            self.rx.reject("wrong_sample", f"sample {older} incomplete when {k} began")
            self._hold("incomplete_sample")
        got = self.parts.setdefault(k, {})
        if d.frame_id in got:
            self.rx.reject("wrong_sample", f"second {d.name} for sample {k}")
            return
        got[d.frame_id] = d
        if len(got) == len(proto.SAMPLE_FRAMES):
            del self.parts[k]
            self.on_sample(k, got)

    def _abandon(self, k: int) -> None:
        """Sample k will not be decided on: idle the drive for sample k+1."""
        self.parts.pop(k, None)
        self.k_last = max(self.k_last, k)
        self._idle(k + 1)

    def _decide(self, s: Sample) -> None:
        """Run the law on sample s, send the command for s.k + 1, book the tracking. A law
        that refused (a non-finite value) has decided idle: hold, with its reason."""
        d = self.ctl.step(s)
        self._cmd(d.k, d.chamber_piston, d.mode_piston, d.chamber_rod, d.mode_rod,
                  d.u_piston, d.u_rod)
        if d.fault:
            self._hold(d.fault)
            return
        self.samples_run += 1
        self.errors.append(s.position_m - self.ctl.ref(s.k * self.ts))
        self.pressure_errors.append(s.pressure_rod_pa - self.ctl.p_rod_ref)
        self.decisions.append((d.k, d.mode_piston, d.mode_rod))

    def _on_silence(self) -> None:
        """No sample for the sample timeout (2 periods): hold, in whatever state, and
        re-learn the E2E counters from the next frames (a restarted peer counts from 0)."""
        self._silent = True
        self.rx.last_counter.clear()
        self._hold("sample_timeout")

    def _hold(self, reason: str) -> None:
        if self.state in ("RUN", "READY", "HOLD"):
            self._set("HOLD" if self.state != "READY" else "READY", reason, self.k_last)
        self.good_run = 0

    def on_sample(self, k: int, f: dict[int, proto.Decoded]) -> None:
        t_in = time.perf_counter()
        consecutive = k == self.k_last + 1
        self.k_last = k
        self._last_sample_t = time.monotonic()
        self._silent = False
        p = f[proto.PRESSURE].signals
        x = f[proto.POSITION].signals["Position"] * 1e-3
        s = Sample(k, p["PressurePiston"] * 1e5, p["PressureRod"] * 1e5, x)
        if not consecutive:
            self._hold("out_of_order")
        if self._swap is not None:  # the sample boundary: the decision for k+1 on is new
            self._apply_swap(k + 1)
        if self.state == "RUN":
            self._decide(s)
        else:
            self.good_run += 1
            if self.good_run >= self.resume_samples:
                self.ctl.reset(s)  # estimate from this sample, bumpless integral states
                self._set("RUN", "none", k)
                self._decide(s)
                if len(self.resume_u) < 1000:  # the first command of each resume: ~0
                    self.resume_u.append(max(abs(self.ctl.u[0]), abs(self.ctl.u[1])))
            else:
                self._idle(k + 1)
        dt = (time.perf_counter() - t_in) * 1e6
        self.compute_us.append(dt)
        if dt > (self.ts - self.valve_margin_s) * 1e6:
            self.deadline_misses += 1
            if len(self.miss_samples) < 100:
                self.miss_samples.append(k)

    # -- the loop ------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Run the control law and the codec once on a made-up sample, then reset: the
        first call of each pays for lazy initialisation (LAPACK, caches), which must not
        land on the first real deadline."""
        s = Sample(0, 40e5, 40e5, 0.1)
        self.ctl.reset(s)
        for k in range(3):
            self.ctl.step(Sample(k, 40e5, 40e5, 0.1))
        self.codec.decode(self.codec.valve_cmd(1, 0, IDLE, 0, IDLE, 0.0, 0.0, 0))
        self.ctl.reset()

    def run(self) -> dict[str, Any]:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self.stop)
        self.warm_up()
        self._set("READY", "waiting_for_stream", -1)
        if self.service is not None:
            self.service.start()
        announce_ready(self.ready_fd)  # the loopback waits for this, not for a sleep
        if self.notify is not None:
            self.notify("READY=1")
            self.notify(f"STATUS=READY, gains {self.ctl.g.id}")
        gc.collect()
        gc.disable()  # no collector pauses in the loop; reference cycles are not made here
        t_start = time.monotonic()
        try:
            while not self._stop:
                now = time.monotonic()
                if self.duration is not None and now - t_start > self.duration:
                    break
                if (self.end_after_silence is not None and self.k_last >= 0
                        and now - self._last_rx > self.end_after_silence):
                    break
                wait = 0.05
                if self._last_sample_t is not None and not self._silent:
                    late = now - self._last_sample_t - self.timeout_s
                    if late > 0:
                        self._on_silence()
                    else:
                        wait = min(wait, -late)  # wake exactly at the timeout
                if self._swap is not None and self.state != "RUN":
                    self._apply_swap(self.k_last + 1)  # no decisions running: swap now
                self._periodic(now)
                try:
                    # wake at the sample timeout, and at least every 50 ms, so the 100 ms
                    # heartbeat and the watchdog keep their cycle while no frames come
                    msg = self.bus.recv(timeout=wait)
                except MalformedFrame as exc:  # not a frame: one rejection, the bus is fine
                    self.rx.malformed(str(exc))
                    continue
                except can.CanError:
                    self._hold("bus_error")
                    time.sleep(self.ts)  # a bus that went down: poll, do not spin
                    continue
                if msg is not None:
                    self.on_frame(msg)
        finally:
            gc.enable()
            if self.service is not None:
                self.service.stop()
            if self.notify is not None:
                self.notify("STOPPING=1")
            self._set(self.state, "shutdown", self.k_last)
            if self.logger:
                self.logger.stop()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        e = np.asarray(self.errors)
        pe = np.asarray(self.pressure_errors)
        cu = np.asarray(self.compute_us) if self.compute_us else np.array([math.nan])
        return {
            "node": "controller", "gains_id": self.ctl.g.id, "state": self.state,
            "samples_run": self.samples_run, "last_sample": self.k_last,
            "deadline_misses": self.deadline_misses, "miss_samples": self.miss_samples,
            "rejected_frames": dict(self.rx.rejected), "error_frames": self.error_frames,
            "send_errors": dict(self.send_errors), "tx_retries": self.tx_retries,
            "transitions": list(self.transitions),
            "transition_t": list(self.transition_t), "resyncs": self.resyncs,
            "rms_position_error_m": float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan,
            "max_position_error_m": float(np.abs(e).max()) if e.size else math.nan,
            "max_pressure_error_bar": float(np.abs(pe).max() / 1e5) if pe.size else math.nan,
            "compute_us": {"p50": float(np.percentile(cu, 50)),
                           "p99": float(np.percentile(cu, 99)), "max": float(cu.max())},
            "first_run_sample": self.first_run_sample,
            "gain_switches": self.gain_switches, "holds": self.holds,
            "resume_u_max": max(self.resume_u, default=0.0), "resumes": len(self.resume_u),
            "sample_timeouts": self.sample_timeouts, "watchdog_pings": self.watchdog_pings,
            "gain_service": self.service.info() if self.service is not None else None,
        }


def log_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)

