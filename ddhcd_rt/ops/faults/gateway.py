"""The fault gateway: joins the controller's bus and the rig's, forwards each node's
frames to the other (as a CAN gateway with filters would), follows the rig's sample and
position, opens the fault window at the rig's ``start_sample`` and hands each frame and
sample in it to the fault kind (``kinds``). With both nodes on one bus (the floods) it
only watches. All times are ``time.monotonic()``, which every process shares.
"""

from __future__ import annotations

import contextlib
import heapq
import math
import os
import select
import threading
import time
from collections import Counter, deque
from typing import Any

import can

from ddhcd_rt.ops.faults.kinds import FaultKind
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import MalformedFrame, open_bus, received_age

SETTLE_S = 0.1  # s: the strokes latched before a fault run out (half a revolution is 20 ms)
FORWARD_TO_RIG = frozenset({proto.VALVE_CMD, proto.CTRL_STATUS})  # what the rig takes
# the rig's frames, and its INFO frames for ``ddhcd status`` on the controller's bus
FORWARD_TO_CTL = frozenset({proto.SHAFT, proto.PRESSURE, proto.POSITION, proto.ACCUMULATOR,
                            proto.RIG_STATUS, proto.RIG_INFO})


class Gateway(threading.Thread):
    """Forwards between ``ctl_bus`` and ``rig_bus`` and applies ``kind`` in the window
    (from the rig's ``start_sample`` for ``window_s``). ``on_start``/``on_end`` are called
    from this thread when the window opens and closes."""

    def __init__(self, ctl_bus: str, rig_bus: str, kind: FaultKind | None, *,
                 sample_period_s: float = 2e-3, on_start: Any = None, on_end: Any = None
                 ) -> None:
        super().__init__(name="fault-gateway", daemon=True)
        self.ts = sample_period_s
        self.specs = (ctl_bus, rig_bus)
        self.kind = kind
        self.on_start, self.on_end = on_start, on_end
        self.ready = threading.Event()
        self._halt = threading.Event()
        self.error: str | None = None
        self.k = -1                      # the rig's latest sample (SHAFT tag)
        # the controller said RUN in its heartbeat: the window opens only then (a fault
        # on a controller still starting tests nothing; a slow machine starts it late)
        self.ctl_running = False
        self.shafts = 0                  # the rig's samples seen (every SHAFT, restarts too)
        self.shafts_at_end = 0           # ... when the window closed
        # after the window: the rig's samples seen while the controller's last heartbeat
        # said RUN (None until one did): the runner ends the rig once there are enough,
        # and that is the run's recovery (a loaded machine may hold the controller again
        # now and then on a late sample; a controller stuck in HOLD never gets there)
        self.samples_after_recovery: int | None = None
        self._ctl_run_now = False
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.k_start: int | None = None
        self.ended = False
        self.first_hit: dict[str, tuple[float, int] | None] = {"to_ctl": None, "to_rig": None}
        self.hits: Counter[str] = Counter()       # "to_ctl:drop", ...
        self.forwarded: Counter[str] = Counter()
        self.send_errors: Counter[str] = Counter()
        self.x_mm: float | None = None            # last position seen (mm)
        self.x0_mm: float | None = None
        self.trace: list[tuple[float, float]] = []  # (t, x mm) while nobody drives
        self._drifting = False
        self._delayed: list[tuple[float, int, str, can.Message]] = []
        self._held_until: dict[str, float] = {}  # the newest held frame's due time, by way
        self._seq = 0
        self._history = {"to_ctl": deque(maxlen=2000), "to_rig": deque(maxlen=2000)}
        # the way of each sample through the gateway: the rig's SHAFT of sample k towards
        # the controller and the controller's VALVE_CMD of sample k towards the rig, when
        # it came in and when it went on (monotonic s), and the command's plan length: the
        # runner tells from them which link made a sample too late for the plans
        self.passages: dict[str, dict[int, list[float]]] = {"to_ctl": {}, "to_rig": {}}
        self.codec = proto.Codec()
        self._t_in: float | None = None  # the arrival of the frame a kind transforms

    # -- what a fault kind may use ---------------------------------------------------------
    def hit(self, direction: str, what: str, fid: int, msg: can.Message | None = None
            ) -> None:
        """Count a frame the fault touched; the first one each way starts the clock of that
        side's detection (towards the rig only a valve command counts: the rig rejects a
        bad heartbeat, and has nothing to idle for it). The clock starts when the frame
        came in to the gateway (a gateway the machine stalled takes its backlog late), at
        the rig's sample then: for a valve command ``msg``, the one it answers (its own
        sample less one), not the newest the gateway has seen by the time it takes it."""
        self.hits[f"{direction}:{what}"] += 1
        if self.first_hit[direction] is None and (direction == "to_ctl"
                                                  or fid == proto.VALVE_CMD):
            k = self.k
            if msg is not None and fid == proto.VALVE_CMD:
                with contextlib.suppress(proto.FrameError):
                    tag = int(self.codec.decode(msg).signals["Sample"])
                    k = proto.unwrap_sample(tag, self.k) - 1
            t = self._t_in if self._t_in is not None else time.monotonic()
            self.first_hit[direction] = (t, k)

    def inject(self, direction: str, what: str, m: can.Message) -> None:
        self.hit(direction, what, m.arbitration_id)
        self._send(direction, m)

    def later(self, direction: str, m: can.Message, delay_s: float) -> None:
        """Forward ``m`` ``delay_s`` from now, and never before a frame held that way
        earlier: a link that delays is a queue, first in, first out."""
        self._hold(direction, m, max(time.monotonic() + delay_s,
                                     self._held_until.get(direction, -math.inf)))

    def _hold(self, direction: str, m: can.Message, due: float) -> None:
        self._seq += 1
        self._held_until[direction] = due
        heapq.heappush(self._delayed, (due, self._seq, direction, m))

    def _forward(self, direction: str, m: can.Message) -> None:
        """Forward ``m`` now, or, while frames of that way are still held (a delay that
        just ended), behind them: the link keeps the order its frames came in. A held
        frame whose time has come but which the loop has not sent yet (it ticks after
        this frame's turn; a loaded machine's loop is late) still goes first."""
        if any(d == direction for _, _, d, _ in self._delayed):
            self._hold(direction, m, max(self._held_until.get(direction, -math.inf),
                                         time.monotonic()))
        else:
            self._send(direction, m)

    def recorded(self, direction: str, ids: tuple[int, ...], k_max: int) -> can.Message | None:
        """The newest frame forwarded that way with one of ``ids`` at rig sample <= k_max."""
        return next((m for k, m in reversed(self._history[direction])
                     if k <= k_max and m.arbitration_id in ids), None)

    # -- the loop -------------------------------------------------------------------------
    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        try:
            self._run()
        except Exception as exc:  # reported by the runner; the loopback then fails
            self.error = f"{type(exc).__name__}: {exc}"
            self.ready.set()

    def _run(self) -> None:
        if self.specs[0] == self.specs[1]:
            return self._watch()
        with contextlib.suppress(OSError):  # the gateway is the bus: let it preempt others
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        a, b = open_bus(self.specs[0]), open_bus(self.specs[1])
        self.bus = {"to_rig": b, "to_ctl": a}
        side = {a.fileno(): (a, "to_rig"), b.fileno(): (b, "to_ctl")}
        self.ready.set()
        try:
            while not self._halt.is_set():
                now = time.monotonic()
                due = [now + 0.01]
                if self._delayed:
                    due.append(self._delayed[0][0])
                if self.t_end is not None and not self.ended:
                    due.append(self.t_end)
                ready, _, _ = select.select(list(side), [], [], max(0.0, min(due) - now))
                for fd in ready:
                    bus, direction = side[fd]
                    while True:
                        try:
                            m = bus.recv(timeout=0)
                        except MalformedFrame:  # not a frame: nothing to forward
                            self.hits[f"{direction}:malformed_dropped"] += 1
                            continue
                        if m is None:
                            break
                        self._on(m, direction)
                self._tick(time.monotonic())
        finally:
            a.shutdown()
            b.shutdown()

    def _watch(self) -> None:
        """Both nodes on one bus: forward nothing, only follow the rig's samples and
        position to open and close the window, at normal priority, as any listener."""
        with open_bus(self.specs[0], receive_ids=(proto.SHAFT, proto.POSITION,
                                                  proto.CTRL_STATUS)) as bus:
            self.ready.set()
            while not self._halt.is_set():
                try:
                    m = bus.recv(timeout=0.01)
                except MalformedFrame:
                    continue
                if m is not None:
                    self._track(m)
                self._tick(time.monotonic())

    def _active(self) -> bool:
        return self.t_start is not None and not self.ended

    def _tick(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, _, direction, m = heapq.heappop(self._delayed)
            self._send(direction, m)
        if self.t_end is not None and not self.ended and now >= self.t_end:
            self.ended = True
            self.shafts_at_end = self.shafts
            if self.on_end:
                self.on_end()

    # -- frames ---------------------------------------------------------------------------
    def _send(self, direction: str, m: can.Message) -> None:
        try:
            self.bus[direction].send(m)
            self.forwarded[direction] += 1
        except can.CanError as exc:
            self.send_errors[f"{direction}:{type(exc).__name__}"] += 1
            return
        self._passage(direction, m, 1, time.monotonic())

    def _passage(self, direction: str, m: can.Message, leg: int, t: float) -> None:
        """Note when (``t``, monotonic s) a sample's SHAFT (towards the controller) or
        VALVE_CMD (towards the rig) came in (``leg`` 0) or went on (1); a frame that does
        not decode (a fault made it so) has no sample to note."""
        if m.arbitration_id != (proto.SHAFT if direction == "to_ctl" else proto.VALVE_CMD):
            return
        try:
            d = self.codec.decode(m)
        except proto.FrameError:
            return
        rec = self.passages[direction].setdefault(
            int(d.signals["Sample"]), [math.nan, math.nan, math.nan])
        if math.isnan(rec[leg]):  # the first time: a replayed copy is not the sample's way
            rec[leg] = t
        if direction == "to_rig":
            rec[2] = float(d.signals["PlanLength"])

    def _on(self, m: can.Message, direction: str) -> None:
        if m.is_error_frame or m.is_extended_id or m.is_remote_frame:
            return
        fid = m.arbitration_id
        if fid not in (FORWARD_TO_RIG if direction == "to_rig" else FORWARD_TO_CTL):
            return  # the other side's frames echoed back, or nobody's
        out: can.Message | None = can.Message(arbitration_id=fid, data=bytes(m.data),
                                              is_extended_id=False, dlc=m.dlc)
        if direction == "to_ctl" or fid == proto.CTRL_STATUS:
            self._track(out)
        if direction == "to_rig" and self._drifting and self.ended and \
                fid == proto.VALVE_CMD:
            self._drifting = False  # somebody drives the cylinder again
        self._history[direction].append((self.k, out))
        # came in: the kernel's receive time (the bus's timestamp, wall clock), so that a
        # gateway late to read it is the gateway's delay, not the sender's
        t_in = time.monotonic() - min(received_age(m), 1.0)
        self._passage(direction, out, 0, t_in)
        active = self.kind is not None and self._active()
        if active:
            self._t_in = t_in      # for ``hit``: the frame being transformed came in then
            try:
                out = self.kind.transform(self, direction, out)
            finally:
                self._t_in = None
            if out is None:
                return
        self._forward(direction, out)
        if active and direction == "to_ctl" and fid == proto.SHAFT:
            self.kind.per_sample(self)

    def _track(self, m: can.Message) -> None:
        """The rig's sample and position from its frames, the controller's state from its
        heartbeat; opens the fault window at the first sample from ``start_sample`` on
        with the controller in RUN."""
        try:
            d = self.codec.decode(m)
        except proto.FrameError:
            return
        now = time.monotonic()
        if m.arbitration_id == proto.CTRL_STATUS:
            running = int(d.signals["State"]) == int(proto.State.RUN)
            self.ctl_running = self.ctl_running or running
            self._ctl_run_now = running
            if running and self.ended and self.samples_after_recovery is None:
                self.samples_after_recovery = 0
            return
        if m.arbitration_id == proto.SHAFT:
            self.k = int(d.signals["Sample"])
            self.shafts += 1
            if self.samples_after_recovery is not None and self._ctl_run_now:
                self.samples_after_recovery += 1
            if self.kind is not None and self.t_start is None and self.ctl_running and \
                    self.k >= self.kind.f.start_sample:
                self.t_start = now
                self.t_end = now + self.kind.f.window_s
                self.k_start = self.k
                self.x0_mm = self.x_mm
                self._drifting = True
                self.kind.opened(self)
                if self.on_start:
                    self.on_start()
        elif m.arbitration_id == proto.POSITION:
            self.x_mm = float(d.signals["Position"])
            if self._drifting and self.x0_mm is not None:
                self.trace.append((now, self.x_mm))
        if self.kind is not None:
            self.kind.observe(self, m.arbitration_id, now)

    def drift(self, settle_s: float = SETTLE_S) -> dict[str, float | None]:
        """How far the cylinder moved while nobody drove it (mm): ``drift_mm`` from the
        start, which includes the strokes already latched (up to half a revolution) and
        the stopping of the moving mass; ``creep_mm`` after ``settle_s``: no oil moves
        then (zero strokes), what is left is the friction law's creep (docs/model.md,
        "Holding")."""
        if self.x0_mm is None or not self.trace or self.t_start is None:
            return {"drift_mm": None, "creep_mm": None}
        drift = max(abs(x - self.x0_mm) for _, x in self.trace)
        late = [x for t, x in self.trace if t >= self.t_start + settle_s]
        creep = max(abs(x - late[0]) for x in late) if late else None
        return {"drift_mm": drift, "creep_mm": creep}

    def report(self) -> dict[str, Any]:
        return {"start_sample": self.k_start, "t_start": self.t_start, "t_end": self.t_end,
                "first_hit": self.first_hit, "injected": dict(self.hits),
                "forwarded": dict(self.forwarded), "send_errors": dict(self.send_errors),
                "passages": self.passages,
                "samples_after_recovery": self.samples_after_recovery,
                **self.drift(), "error": self.error}
