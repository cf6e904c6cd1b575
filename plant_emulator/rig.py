"""The plant emulator as a CAN node: it plays the DDM test rig over the same frames.

Per sample k (docs/protocol.md, "Timing"):

1. at the sample instant (``--realtime``: the absolute deadline t0 + k T_s) publish
   SHAFT, PRESSURE, POSITION for sample k (POSITION says what was applied at k - 1;
   ACCUMULATOR, RIG_STATUS and RIG_INFO at their DBC cycle times: every 5 and 50 samples
   at 1500 rpm);
2. latch sample k by the rule: the fresh command for k if it came before its deadline,
   else the newest command whose plan covers k, else idle; count which;
3. integrate the plant over [k, k+1];
4. receive commands until the deadline of sample k+1 minus the valve margin (a late one
   is kept: its plan may cover the samples after it); ``--lockstep``: until the command
   for k+1 arrives, or a timeout.

``--bitrate N`` runs this node's frames and the controller's through a model of one
classic CAN bus (``wire.wiretime.CanWire``): a frame goes onto the bus, or to the latch,
when the model has it off the wire.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import islice
from typing import Any

import can

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.stats import percentiles
from ddhcd_rt.core.timing import BANK_NAMES, IDLE, MOTOR, PUMP, motor_slot, pump_slot
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import received_at
from ddhcd_rt.wire.node import Node
from ddhcd_rt.wire.protocol import Codec
from ddhcd_rt.wire.wiretime import CanWire
from plant_emulator.latch import CommandLatch
from plant_emulator.specimen import RigSetup

HISTORY = 1 << 20
HB_LOST_CYCLES = 3  # the controller's heartbeat is lost after this many of its cycles


@dataclass
class RigStats:
    samples: int = 0
    commands_ok: int = 0
    late: int = 0        # commands that came after their sample's deadline
    missing: int = 0     # samples without a fresh command (a plan covered it, or idle)
    bad: int = 0         # a command's entry with an invalid mode
    fresh: int = 0       # what was applied, by source: the sample's own command, ...
    planned: Counter[int] = field(default_factory=Counter)  # ... a plan, by its age ...
    idled: int = 0       # ... or nothing valid: every chamber of that sample idle
    idled_late: int = 0  # of those, latched with this node itself over a period late (its
    #                      own stall: a real rig is hardware, the emulator's platform is not)
    unheard: int = 0     # samples idled before any controller had commanded
    # per-sample records, bounded: a rig service runs for days (the last HISTORY samples,
    # 35 min at 2 ms; the figures of a run are over those)
    lateness_us: deque[float] = field(default_factory=lambda: deque(maxlen=HISTORY))
    latency_us: deque[float] = field(default_factory=lambda: deque(maxlen=HISTORY))
    bad_reasons: Counter[str] = field(default_factory=Counter)
    phase_us: deque[tuple[float, float]] = field(  # publish, step
        default_factory=lambda: deque(maxlen=HISTORY))
    # (sample, "planned" | "idled" | "late" | "bad", monotonic s): each sample without a
    # fresh command (what the rig fell back to), each late command and each bad entry, the
    # first EVENTS of them (the fault runner times the rig's reaction with it)
    events: list[tuple[int, str, float]] = field(default_factory=list)


EVENTS = 20000


SPIN_S = 0.3e-3  # the last part of a wait is spent spinning: time.sleep overshoots ~80 us


def _wait_until(deadline: float) -> None:
    """Sleep, then spin, until the monotonic clock reaches ``deadline`` (s)."""
    rem = deadline - time.monotonic()
    if rem > SPIN_S:
        time.sleep(rem - SPIN_S)
    while time.monotonic() < deadline:
        pass


class RigNode(Node):
    """One emulated rig on one bus (the base: ``wire.node.Node``)."""

    status_id, info_id = proto.RIG_STATUS, proto.RIG_INFO

    def __init__(self, params: Params, bus: can.BusABC | Callable[[], can.BusABC], *,
                 realtime: bool = True,
                 duration_s: float = 10.0, lockstep_timeout_s: float = 1.0,
                 codec: Codec | None = None, record_strokes: bool = False,
                 ready_fd: int | None = None, start_fd: int | None = None,
                 bitrate: float | None = None, rig: RigSetup | None = None) -> None:
        super().__init__(bus, accept_ids=proto.CTRL_TO_RIG, codec=codec, ready_fd=ready_fd,
                         start_fd=start_fd)
        self.params = params
        self.realtime = realtime
        # the rig that is not its model: its specimen, its sensors, its chamber faults
        self.rig = rig if rig is not None else RigSetup()
        self.plant = self.rig.plant(params)
        self.sensors = self.rig.sensors(self.plant.params)
        self.n = params.ddm.chambers_per_bank
        self.ts = params.ddm.sample_period_s
        self.n_samples = int(round(duration_s / self.ts))
        self.margin = params.hil.valve_margin_s
        self.lockstep_timeout = lockstep_timeout_s
        # the monitoring frames keep their DBC cycle times at any shaft speed
        self.acc_every = self.codec.every_samples(proto.ACCUMULATOR, self.ts)
        self.status_every = self.codec.every_samples(proto.RIG_STATUS, self.ts)
        self.stats = RigStats()
        self.latch = CommandLatch()
        self.recv_errors: Counter[str] = Counter()  # receive errors by kind
        self._t_pub = 0.0
        self._last_ok = -1
        self.applied: tuple[int, int, str, int] = (IDLE, IDLE, "none", 0)  # at the sample
        #                                                  before: reported in POSITION
        self._k = 0
        self._t0 = 0.0   # monotonic s: sample 0's instant
        self._carry: list[can.Message] = []  # received, but arrived after the latch's cut
        self._hb_t: float | None = None   # when the controller's heartbeat last arrived
        self.hb_lost_s = HB_LOST_CYCLES * self.codec.cycle_s(proto.CTRL_STATUS)
        self._late_s = 0.0    # how late this node was at the present sample (s)
        self.record_strokes = record_strokes
        self.strokes: list[int] = []  # pump + motor strokes completed by each sample's end
        # a real bus's time (--bitrate): this node's frames and the controller's through one
        # modelled CAN wire; a frame goes on (or is taken from) the bus when it is off it
        self.wire = CanWire(bitrate) if bitrate else None

    # -- frames ---------------------------------------------------------------------------
    def send(self, msg: can.Message, deadline: float = 0.0) -> bool:
        """With a wire model: queued on the wire now, onto the bus when it is off it
        (``_wire``); else the base's send."""
        if self.wire is not None:
            self.wire.submit(msg, time.monotonic(), "rig")
            return True
        return super().send(msg, deadline)

    def _wire(self, k_next: int) -> None:
        """The frames the wire model has carried by now: the rig's onto the bus, the
        controller's to the latch (as received then)."""
        assert self.wire is not None
        for msg, origin, t in self.wire.done(time.monotonic()):
            if origin == "rig":
                super().send(msg, t + self.ts / 4)
                if msg.arbitration_id == proto.POSITION:
                    self._t_pub = t
            else:
                self._on_frame(msg, k_next, t_rx=t)

    def _send(self, msg: can.Message) -> None:
        """Send; a full transmit queue is retried for up to a quarter sample period (the
        controller needs the frames before it can decide), then the frame is counted and
        dropped: the controller then misses the sample and holds. A bus that is down:
        counted, the shaft keeps turning."""
        self.send(msg, time.monotonic() + self.ts / 4)

    def on_bus_error(self, exc: can.CanError, timeout: float) -> None:
        self.recv_errors[type(exc).__name__] += 1
        time.sleep(min(timeout, self.ts / 4))  # poll the dead bus, do not spin on it

    def publish(self, k: int) -> None:
        m = self.sensors.read(self.plant.measure())
        c = self.codec
        self._send(c.shaft(k, m.shaft_angle_rad, m.shaft_speed_rad_s, self.alive.next(proto.SHAFT)))
        self._send(c.pressure(k, m.pressure_piston_pa, m.pressure_rod_pa,
                              self.alive.next(proto.PRESSURE)))
        pos = c.position(k, m.position_m, self.alive.next(proto.POSITION), self.applied)
        if self.wire is None:
            # the sample's last frame goes out in this send: from before the call, as a
            # controller woken on this CPU may run (and answer) before the call returns
            # (with a wire: when POSITION is off it, ``_wire``)
            self._t_pub = time.monotonic()
        self._send(pos)
        if k % self.acc_every == 0:
            self._send(c.accumulator(k, m.pressure_acc_piston_pa, m.pressure_acc_rod_pa,
                                     self.alive.next(proto.ACCUMULATOR)))
        if k % self.status_every == 0:
            self.heartbeat()
            self.info()

    def status_signals(self) -> dict[str, Any]:
        s = self.stats
        state = "RUN" if self._k - self._last_ok < self.status_every else "NO_COMMANDS"
        # the counters held at their 16-bit fields (a starved or idle rig misses 500
        # commands a second); the INFO groups and the summary keep the full counts
        return {"State": proto.RIG_STATE[state], **self.codec.saturate(self.status_id, {
            "LateCommands": s.late, "MissingCommands": s.missing, "BadCommands": s.bad})}

    def info_signals(self, mux: int) -> dict[str, Any]:
        s = self.stats
        if mux == 0:
            return {"UptimeS": self.uptime_s, "RejectedFrames": self.rx.total_rejected}
        if mux == 1:
            return {"Samples": s.samples & 0xFFFFFFFF, "MissingCommands": s.missing}
        if mux == 2:
            return {"LateCommands": s.late, "BadCommands": s.bad}
        if mux == 3:
            return {"LatenessMaxUs": int(max(islice(reversed(s.lateness_us), 5000),
                                             default=0.0)),
                    "SendErrors": sum(self.send_errors.values())}
        if mux == 7:
            return {"FreshCommands": s.fresh & 0xFFFFFFFF, "IdledSamples": s.idled}
        ages = range(1, 4) if mux == 8 else range(4, 8)
        return {f"PlannedAge{a}": s.planned[a] for a in ages}

    def _on_frame(self, msg: can.Message, k_next: int, t_rx: float | None = None) -> None:
        """A frame from the controller, taken at ``t_rx`` (monotonic s; default: its
        receive timestamp), for the latch of sample ``k_next`` on: a heartbeat is timed,
        a command offered to the latch (``CommandLatch.offer``: kept only while it can
        still be applied), a counter error reported to it."""
        if t_rx is None:
            t_rx = received_at(msg)
        d = self.rx.accept(msg)
        if d is None:
            if msg.arbitration_id == proto.VALVE_CMD and self.rx.failed in (
                    "counter_repeat", "counter_skip"):
                self.latch.counter_error(self.rx.last_rejected, k_next)
            return
        if d.frame_id == proto.CTRL_STATUS:
            self._hb_t = t_rx if self._hb_t is None else max(self._hb_t, t_rx)
            return
        if d.frame_id != proto.VALVE_CMD:
            return
        verdict, full = self.latch.offer(d, k_next)
        if verdict == "wrong_sample":
            self.rx.reject("wrong_sample", f"VALVE_CMD for sample {full}: the rig's next "
                                           f"is {k_next}")
        elif verdict in ("stale", "late"):
            self.stats.late += 1
            self._event(full, "late")
            if verdict == "stale":
                self.rx.reject("stale", f"VALVE_CMD for sample {full}: its plan ends before "
                                        f"{k_next}")
        else:
            self.stats.latency_us.append((t_rx - self._t_pub) * 1e6)

    @property
    def pending(self) -> dict[int, proto.Decoded]:
        """The commands kept for the samples to come (the latch's)."""
        return self.latch.pending

    def _latch(self, k: int) -> None:
        """Apply what the latch rule gives for sample k, count its source, and keep what
        was applied for the report in the frames of k + 1. In real time, a controller
        whose heartbeat stopped (none arrived for ``hb_lost_s``) has nothing stored that
        may still be applied (in lock-step the rig waits for each command: a controller
        that stops leaves it on the plans' reach, one timeout a sample)."""
        if (self.realtime and self._hb_t is not None
                and time.monotonic() - self._hb_t > self.hb_lost_s):
            self.latch.drop("heartbeat_lost")
        got = self.latch.choose(k)
        d, j, source = got.command, got.entry, got.source
        heard = self.latch.heard
        if source != "fresh" and (d is not None or heard):
            self.stats.missing += 1
            # an idle while this node itself was over a period late is the platform's
            # stall of the rig, not a command the controller failed to deliver
            late = source == "idled" and self._late_s > self.ts
            self._event(k, "idled_late" if late else source)
        modes, bad = self.latch.modes(got)
        if bad:
            self.stats.bad += bad
            self.stats.bad_reasons["bad_mode"] += bad
            for _ in range(bad):
                self._event(k, "bad")
        if d is not None:
            self._last_ok = k
            self.stats.commands_ok += source == "fresh"
        for bank, mode in enumerate(modes):
            if mode == PUMP:
                self.plant.set_decision(bank, pump_slot(k, self.n), PUMP)
            elif mode == MOTOR:
                self.plant.set_decision(bank, motor_slot(k, self.n), MOTOR)
            else:
                self.plant.set_decision(bank, motor_slot(k, self.n), IDLE)
                self.plant.set_decision(bank, pump_slot(k, self.n), IDLE)
        if d is None and not heard:
            source = "none"  # no controller has commanded yet: nobody to have missed
            self.stats.unheard += 1
        elif source == "fresh":
            self.stats.fresh += 1
        elif source == "planned":
            self.stats.planned[j] += 1
        else:
            self.stats.idled += 1
            self.stats.idled_late += self._late_s > self.ts
        self.applied = (modes[0], modes[1], source, j)

    def _event(self, k: int, kind: str) -> None:
        if len(self.stats.events) < EVENTS:
            self.stats.events.append((k, kind, time.monotonic()))

    # -- the loop -------------------------------------------------------------------------
    def warm_up(self) -> None:
        self.plant.advance_samples(0)  # load the compiled kernel before the clock starts

    def loop(self) -> None:
        t0 = self._t0 = time.monotonic() + 0.05
        k = 0
        while k < self.n_samples and not self._stop:
            self._k = k
            if self.realtime:
                deadline = t0 + k * self.ts
                _wait_until(deadline)
                self._late_s = time.monotonic() - deadline
                self.stats.lateness_us.append(self._late_s * 1e6)
            ta = time.perf_counter()
            self.publish(k)
            tb = time.perf_counter()
            self._latch(k)
            self.plant.advance_samples(1)
            tc = time.perf_counter()
            self.stats.phase_us.append(((tb - ta) * 1e6, (tc - tb) * 1e6))
            if self.record_strokes:  # after the timing: not part of the plant step
                t = self.plant.totals()
                self.strokes.append(int(t["pump_strokes"] + t["motor_strokes"]))
            self.stats.samples += 1
            k += 1
            if self.realtime:  # commands for k until its deadline minus the valve margin
                self._receive(k, t0 + k * self.ts - self.margin, until_command=False)
            else:  # lock-step: until the command for k is here (or the timeout)
                self._receive(k, time.monotonic() + self.lockstep_timeout, until_command=True)
        if self.wire is not None:  # what this node still had on the wire goes out
            for msg, origin, _ in self.wire.done(math.inf):
                if origin == "rig":
                    super().send(msg)

    def _receive(self, k: int, until: float, until_command: bool) -> None:
        """Take the controller's frames for the latch of sample k until ``until``
        (monotonic s). Real time: a frame counts for k if it *arrived* by then (its
        receive timestamp), as a rig's CAN controller has it in its mailbox whether or not
        the software read it in time: one this process read late (a stall of the emulator,
        not of the controller) still counts, and one read in time but arrived after the
        cut waits for the next sample (``_carry``)."""
        carried, self._carry = self._carry, []
        for msg in carried:
            self._on_frame(msg, k)
        if not until_command and self.wire is None and self.has_queue:
            # a mailbox, as a rig's CAN controller has one: the frames wait in the socket
            # until the cut and are taken then, by their arrival; nobody waits on the
            # socket, so a command's send wakes no one (fewer wake-ups and syscalls; the
            # send's time here changed within the machine's noise, docs/protocol.md)
            rem = until - time.monotonic()
            if rem > 0:
                time.sleep(rem)
            self._take_arrived(k, until)
            return
        while not (until_command and (k in self.latch.pending or self._stop)):
            now = time.monotonic()
            rem = until - now
            if self.wire is not None:
                # what came in meanwhile onto the wire at its time first, then the wire:
                # a frame learnt of late still wins the arbitration it would have won
                while self.queued():
                    m = self.receive(0.0)
                    if m is not None:
                        self._to_wire(m)
                self._wire(k)
                due = self.wire.due()
                if due is not None:
                    rem = min(rem, max(0.0, due - now))
                if rem <= 0 and until - now <= 0:
                    return
            elif rem <= 0:
                return  # (a bus with a queue took the mailbox path above)
            msg = self.receive(rem)
            if msg is None:
                continue
            if self.wire is not None:
                self._to_wire(msg)
            elif not until_command and received_at(msg) > until:
                self._carry.append(msg)  # after the cut: for the next sample
                return
            else:
                self._on_frame(msg, k)

    def _take_arrived(self, k: int, until: float) -> None:
        """The frames that wait in the receive queue and arrived by ``until``, for the
        latch of k; the first one after it is carried to the next sample. A read that
        fails (an interface gone down keeps its socket readable) ends it: the latch is
        due."""
        errors = sum(self.recv_errors.values())
        while self.queued():
            msg = self.receive(0.0)
            if msg is None:
                if sum(self.recv_errors.values()) != errors:
                    return  # the bus failed (counted): latch on what there is
                continue  # dropped by a receive filter, or not a frame (counted)
            if received_at(msg) > until:
                self._carry.append(msg)
                return
            self._on_frame(msg, k)

    def _to_wire(self, msg: can.Message) -> None:
        """A frame of the controller's onto the wire when it was sent (received, here;
        not before this loop began: the wire began then)."""
        assert self.wire is not None
        self.wire.submit(msg, max(self._t0, received_at(msg)), "ctl")

    def summary(self) -> dict[str, Any]:
        s = self.stats
        m = self.plant.measure()
        return {
            "node": "rig", "mode": "realtime" if self.realtime else "lockstep",
            "samples": s.samples, "commands_ok": s.commands_ok, "late_commands": s.late,
            "missing_commands": s.missing, "bad_commands": s.bad,
            "applied": {"fresh": s.fresh, "planned": sum(s.planned.values()),
                        "planned_by_age": {str(a): n for a, n in sorted(s.planned.items())},
                        "idled": s.idled, "idled_while_the_rig_was_late": s.idled_late,
                        "before_a_controller": s.unheard},
            "bad_reasons": dict(s.bad_reasons), "commands_dropped": dict(self.latch.dropped),
            "rejected_frames": dict(self.rx.rejected),
            "lateness_us": percentiles(s.lateness_us),
            "command_latency_us": percentiles(s.latency_us),
            "publish_us": percentiles([p for p, _ in s.phase_us]),
            "plant_step_us": percentiles([q for _, q in s.phase_us]),
            "bus_errors": {**{f"send_error:{k}": v for k, v in self.send_errors.items()},
                           **{f"recv_error:{k}": v for k, v in self.recv_errors.items()}},
            "command_events": list(s.events),
            "t0": self._t0,  # monotonic s: sample k's instant is t0 + k T_s
            **({"strokes": self.strokes} if self.record_strokes else {}),
            "tx_retries": self.tx_retries,
            "final_position_m": m.position_m, "totals": self.plant.totals(),
            **self.rig.as_dict(self.params),
            "chamber_faults_started": [
                {"sample": k, "bank": BANK_NAMES[b], "index": i, "kind": kind}
                for k, b, i, kind in self.plant.faults_started],
            "wire": self.wire.report(time.monotonic()) if self.wire is not None else None,
        }
