"""Fault injection on the loopback (``ddhcd loopback --fault KIND``).

The controller and the plant emulator each get a bus of their own; a gateway between the
two forwards each node's frames to the other (as a CAN gateway with filters would) and, in
one window of the run, injects one fault, on the wire or on a process. Neither node is
changed to be tested. Per fault the runner reports when it began, who noticed and how fast
(both nodes stamp their reactions with the monotonic clock, which all processes share),
the state it led to, what was rejected, how far the cylinder moved while nobody drove it,
and whether the run recovered (docs/operations.md, "Faults").
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import os
import queue
import random
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can

from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import MalformedFrame, default_bus, open_bus, parse, vcan_available

log = logging.getLogger(__name__)

KINDS = ("kill-plant", "kill-controller", "stall-controller", "drop", "delay", "corrupt",
         "replay", "foreign", "flood", "gain-flood")
# which node's reaction is the detection: the one whose input the fault takes away
DETECTED_BY = {"kill-plant": ("controller",), "kill-controller": ("rig",),
               "stall-controller": ("rig",), "foreign": (), "gain-flood": ()}
# foreign frames change nothing: each is rejected and counted where it lands (a wrong DLC
# on a known id), or dropped by the receive filter (an unknown id: kernel on socketcan,
# python-can on udp_multicast), and the genuine frames still come

SETTLE_S = 0.1  # s: the strokes latched before a fault run out (half a revolution is 20 ms)
DRIFT = ("kill-controller", "stall-controller")  # nobody drives the cylinder: how it holds
FORWARD_TO_RIG = frozenset({proto.VALVE_CMD, proto.CTRL_STATUS})  # what the rig takes
# the rig's frames, and its INFO frames for ``ddhcd status`` on the controller's bus
FORWARD_TO_CTL = frozenset({proto.SHAFT, proto.PRESSURE, proto.POSITION, proto.ACCUMULATOR,
                            proto.RIG_STATUS, proto.RIG_INFO})
FLOOD_ID = 0x000  # wins every arbitration on a real bus
FLOODS = ("flood", "gain-flood")  # injected by a flooder process of their own


def start_flooder(f: Fault, bus: str, duration_s: float) -> subprocess.Popen:
    """A process that floods ``bus`` for ``duration_s`` from the moment a line comes on
    its stdin (started ahead, so the flood begins when the window opens): id 0x000, 8
    zero bytes at ``flood_hz`` (``flood``), or random 8-byte GAIN_REQ frames at
    ``gain_flood_hz`` (``gain-flood``), at normal priority; it prints how many it sent."""
    fid, hz, rand = ((FLOOD_ID, f.flood_hz, False) if f.kind == "flood"
                     else (proto.GAIN_REQ, f.gain_flood_hz, True))
    return subprocess.Popen([sys.executable, "-m", "ddhcd_rt.ops.faults", bus, str(fid), str(hz),
                             str(duration_s), "1" if rand else "0", str(f.seed)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _flood_main(argv: list[str]) -> None:
    """``python -m ddhcd_rt.ops.faults BUS ID HZ SECONDS RANDOM SEED`` (start_flooder)."""
    spec, fid, hz, secs, rand, seed = argv
    rng = random.Random(int(seed))
    n, period = 0, 1.0 / float(hz)
    msgs = [can.Message(arbitration_id=int(fid), is_extended_id=False,
                        data=rng.randbytes(8) if rand == "1" else bytes(8)) for _ in range(512)]
    with open_bus(spec) as bus:
        send = bus.send
        mc = getattr(bus, "_multicast", None)
        if mc is not None:  # udp_multicast: the datagrams packed once, sent as they are
            from can.interfaces.udp_multicast.utils import pack_message

            packed = [pack_message(m) for m in msgs]
            msgs = packed  # type: ignore[assignment]

            def send(d: bytes) -> None:  # type: ignore[misc]
                mc.send(d)
        sys.stdin.readline()  # go
        t0 = time.monotonic()
        t_end = t0 + float(secs)
        nxt = t0
        while (now := time.monotonic()) < t_end:
            if now < nxt:
                time.sleep(min(nxt - now, 1e-3))
                continue
            burst = min(64, int((now - nxt) / period) + 1)
            nxt = max(nxt + burst * period, now - 0.01)  # behind by 10 ms: no catch-up
            for _ in range(burst):
                with contextlib.suppress(can.CanError, OSError):
                    send(msgs[n % len(msgs)])
                    n += 1
    print(n, flush=True)


@dataclass(frozen=True)
class Fault:
    """One fault and its window. Times in s, rates in frames/s."""

    kind: str
    start_sample: int = 500      # the rig's sample at which the fault begins
    window_s: float = 0.5        # how long it lasts
    fraction: float = 0.1        # drop, corrupt: the share of frames hit (each direction)
    delay_s: float = 3e-3        # delay: how late every frame is (both directions)
    replay_every: int = 5        # replay: one old frame each way every N samples ...
    replay_age: int = 100        # ... recorded N samples before
    flood_hz: float = 8000.0     # flood: id 0x000 frames on each side (a saturated 1 Mbit/s bus)
    gain_flood_hz: float = 24000.0  # gain-flood: random GAIN_REQ frames to the controller
    seed: int = 1

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"--fault {self.kind!r}: expected one of {', '.join(KINDS)} or all")


def bus_pair(bus: str | None) -> tuple[str, str, str]:
    """(controller's bus, rig's bus, why): two buses the gateway joins. udp_multicast:G
    pairs with the next group; socketcan:vcanN with vcanN+1, which must be up."""
    why = "given"
    if bus is None:
        if vcan_available("vcan0") and vcan_available("vcan1"):
            bus, why = "socketcan:vcan0", "vcan0 and vcan1 are up"
        else:
            bus, why = default_bus()
            if bus.startswith("socketcan"):
                bus, why = default_bus_udp()
    interface, channel = parse(bus)
    if interface == "udp_multicast":
        parts = channel.split(".")
        parts[-1] = str(int(parts[-1]) % 254 + 1)
        return bus, f"udp_multicast:{'.'.join(parts)}", why
    if interface == "socketcan" and channel.rstrip("0123456789") != channel:
        stem = channel.rstrip("0123456789")
        other = f"{stem}{int(channel[len(stem):]) + 1}"
        if not vcan_available(other):
            raise ValueError(f"--fault on {bus} needs a second bus {other} for the rig side "
                             f"(ip link add dev {other} type vcan && ip link set up {other})")
        return bus, f"socketcan:{other}", why
    raise ValueError(f"--fault: cannot pair {bus!r} with a second bus; use udp_multicast:GROUP "
                     "or socketcan:vcanN")


def default_bus_udp() -> tuple[str, str]:
    group = f"239.255.{random.randint(0, 255)}.{random.randint(1, 253)}"
    return f"udp_multicast:{group}", "fault runs need two buses: udp multicast on loopback"


class Gateway(threading.Thread):
    """Forwards rig frames to the controller's bus and controller frames to the rig's bus,
    and injects ``fault`` from the rig's ``start_sample`` for ``window_s``.

    ``on_start``/``on_end`` are called (from this thread) when the window opens and
    closes: the runner signals processes there. All times are ``time.monotonic()``.
    """

    def __init__(self, ctl_bus: str, rig_bus: str, fault: Fault | None, *,
                 sample_period_s: float = 2e-3, on_start: Any = None, on_end: Any = None
                 ) -> None:
        super().__init__(name="fault-gateway", daemon=True)
        self.ts = sample_period_s
        self.specs = (ctl_bus, rig_bus)
        self.fault = fault
        self.on_start, self.on_end = on_start, on_end
        self.rng = random.Random(fault.seed if fault else 0)
        self.ready = threading.Event()
        self._halt = threading.Event()
        self.error: str | None = None
        self.k = -1                      # the rig's latest sample (SHAFT tag)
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
        self._seq = 0
        self._history = {"to_ctl": deque(maxlen=2000), "to_rig": deque(maxlen=2000)}
        self.codec = proto.Codec()
        self._known = {m.frame_id for m in self.codec.db.messages}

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
        """Both nodes on one bus (the floods: another node only adds frames): forward
        nothing, only follow the rig's samples and position to open and close the window,
        at normal priority, as any listener on the bus."""
        with open_bus(self.specs[0], receive_ids=(proto.SHAFT, proto.POSITION)) as bus:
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
            if self.on_end:
                self.on_end(self.fault)

    # -- frames ---------------------------------------------------------------------------
    def _send(self, direction: str, m: can.Message) -> None:
        try:
            self.bus[direction].send(m)
            self.forwarded[direction] += 1
        except can.CanError as exc:
            self.send_errors[f"{direction}:{type(exc).__name__}"] += 1

    def _hit(self, direction: str, what: str, fid: int) -> None:
        """Count a frame the fault touched; the first one each way starts the clock of that
        side's detection (towards the rig only a valve command counts: the rig rejects a
        bad heartbeat, and has nothing to idle for it)."""
        self.hits[f"{direction}:{what}"] += 1
        if self.first_hit[direction] is None and (direction == "to_ctl"
                                                  or fid == proto.VALVE_CMD):
            self.first_hit[direction] = (time.monotonic(), self.k)

    def _inject(self, direction: str, what: str, m: can.Message) -> None:
        self._hit(direction, what, m.arbitration_id)
        self._send(direction, m)

    def _on(self, m: can.Message, direction: str) -> None:
        if m.is_error_frame or m.is_extended_id or m.is_remote_frame:
            return
        fid = m.arbitration_id
        if fid not in (FORWARD_TO_RIG if direction == "to_rig" else FORWARD_TO_CTL):
            return  # the other side's frames echoed back, or nobody's
        out = can.Message(arbitration_id=fid, data=bytes(m.data), is_extended_id=False,
                          dlc=m.dlc)
        if direction == "to_ctl":
            self._track(out)
        elif self._drifting and self.ended and fid == proto.VALVE_CMD:
            self._drifting = False  # somebody drives the cylinder again
        self._history[direction].append((self.k, out))
        f = self.fault
        if f is not None and self._active():
            if f.kind == "drop" and self.rng.random() < f.fraction:
                self._hit(direction, "drop", fid)
                return
            if (f.kind == "corrupt" and fid in self.codec.e2e_ids
                    and self.rng.random() < f.fraction):
                data = bytearray(out.data)
                bit = self.rng.randrange(8 * len(data))
                data[bit // 8] ^= 1 << (bit % 8)
                out = can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False)
                self._hit(direction, "corrupt", fid)
            elif f.kind == "delay":
                self._seq += 1
                heapq.heappush(self._delayed, (time.monotonic() + f.delay_s, self._seq,
                                               direction, out))
                self._hit(direction, "delay", fid)
                return
        self._send(direction, out)
        if direction == "to_ctl" and fid == proto.SHAFT and f is not None and self._active():
            self._per_sample(f)

    def _track(self, m: can.Message) -> None:
        """The rig's sample and position from its frames; opens the fault window."""
        try:
            d = self.codec.decode(m)
        except proto.FrameError:
            return
        if m.arbitration_id == proto.SHAFT:
            self.k = int(d.signals["Sample"])
            f = self.fault
            if f is not None and self.t_start is None and self.k >= f.start_sample:
                self.t_start = time.monotonic()
                self.t_end = self.t_start + f.window_s
                self.k_start = self.k
                self.x0_mm = self.x_mm
                self._drifting = True
                if self.on_start:
                    self.on_start(f)
                if f.kind in DRIFT:
                    self.first_hit["to_rig"] = (self.t_start, self.k)
        elif m.arbitration_id == proto.POSITION:
            now = time.monotonic()
            self.x_mm = float(d.signals["Position"])
            if self._drifting and self.x0_mm is not None:
                self.trace.append((now, self.x_mm))
            if self.fault is not None and self.fault.kind == "kill-plant" and not self.ended:
                # the last frame of a sample: the sample after the last one the killed rig
                # completed is the first missing; the controller's clock starts when it
                # was due
                self.first_hit["to_ctl"] = (now + self.ts, self.k + 1)

    def _per_sample(self, f: Fault) -> None:
        """Injections paced by the rig's samples (after its SHAFT frame went through)."""
        if (f.kind == "replay" and self.k_start is not None
                and (self.k - self.k_start) % f.replay_every == 0):
            # a frame each way that the node decides with, from replay_age samples ago,
            # sent again as it was (CRC and counter valid for that time)
            for direction, ids in (("to_ctl", proto.SAMPLE_FRAMES), ("to_rig", (proto.VALVE_CMD,))):
                old = next((m for k, m in reversed(self._history[direction])
                            if k <= self.k - f.replay_age and m.arbitration_id in ids), None)
                if old is not None:
                    self._inject(direction, "replay", old)
        elif f.kind == "foreign":
            for direction, wrong in (("to_ctl", proto.PRESSURE), ("to_rig", proto.VALVE_CMD)):
                fid = self.rng.choice([i for i in range(0x001, 0x7FF) if i not in self._known])
                n = self.rng.randrange(9)
                self._inject(direction, "unknown_id", can.Message(
                    arbitration_id=fid, data=self.rng.randbytes(n), is_extended_id=False))
                length = self.codec.message(wrong).length
                n = self.rng.choice([i for i in range(9) if i != length])
                self._inject(direction, "wrong_dlc", can.Message(
                    arbitration_id=wrong, data=self.rng.randbytes(n), is_extended_id=False))

    def drift(self, settle_s: float | None = None) -> dict[str, float | None]:
        """How far the cylinder moved while nobody drove it (mm): ``drift_mm`` from the
        start, which includes the strokes already latched (up to half a revolution) and
        the stopping of the moving mass; ``creep_mm`` after ``settle_s``: no oil moves
        then (zero strokes), what is left is the friction law's creep (docs/model.md,
        "Holding")."""
        if self.x0_mm is None or not self.trace or self.t_start is None:
            return {"drift_mm": None, "creep_mm": None}
        settle_s = SETTLE_S if settle_s is None else settle_s
        drift = max(abs(x - self.x0_mm) for _, x in self.trace)
        late = [x for t, x in self.trace if t >= self.t_start + settle_s]
        creep = max(abs(x - late[0]) for x in late) if late else None
        return {"drift_mm": drift, "creep_mm": creep}

    def report(self) -> dict[str, Any]:
        return {"start_sample": self.k_start, "t_start": self.t_start, "t_end": self.t_end,
                "first_hit": self.first_hit, "injected": dict(self.hits),
                "forwarded": dict(self.forwarded), "send_errors": dict(self.send_errors),
                **self.drift(),
                "error": self.error}


# -- the runner ------------------------------------------------------------------------------
def run_fault(fault: Fault, bus: str | None = None, duration_s: float = 3.0,
              gains_path: str | None = None, config: str | None = None,
              startup_timeout_s: float = 900.0) -> dict[str, Any]:
    """One real-time loopback through the gateway with ``fault``; its row of the table."""
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.ops.loopback import Nodes, _resolve_gains, finish

    if fault.kind in FLOODS:  # nothing to change on the way: one bus, a watching gateway
        ctl_bus, why = (bus, "given") if bus else default_bus_udp()
        if not bus and vcan_available("vcan0"):
            ctl_bus, why = "socketcan:vcan0", "vcan0 is up"
        rig_bus = ctl_bus
    else:
        ctl_bus, rig_bus, why = bus_pair(bus)
    ts = load_params(config).ddm.sample_period_s
    log.info("fault %s: controller on %s, rig on %s (%s)", fault.kind, ctl_bus, rig_bus, why)
    events: queue.Queue[tuple[str, Any]] = queue.Queue()
    procs: dict[str, subprocess.Popen] = {}
    killed: set[int] = set()

    floods: list[subprocess.Popen] = []

    def on_start(f: Fault) -> None:
        if f.kind in FLOODS:
            for fl in floods:
                fl.stdin.write("go\n")
                fl.stdin.flush()
            gw.first_hit["to_ctl"] = (time.monotonic(), gw.k)
            return
        who = {"kill-plant": "rig", "kill-controller": "ctl", "stall-controller": "ctl"}.get(
            f.kind)
        if who is None:
            return
        sig = signal.SIGSTOP if f.kind == "stall-controller" else signal.SIGKILL
        if sig == signal.SIGKILL:
            killed.add(procs[who].pid)
        os.kill(procs[who].pid, sig)

    def on_end(f: Fault) -> None:
        if f.kind == "stall-controller":
            os.kill(procs["ctl"].pid, signal.SIGCONT)
        elif f.kind == "kill-plant":
            events.put(("restart", "rig"))
        elif f.kind == "kill-controller":
            events.put(("restart", "ctl"))

    def watch(p: subprocess.Popen) -> None:
        threading.Thread(target=lambda: events.put(("exit", (p, p.wait()))),
                         daemon=True).start()

    with tempfile.TemporaryDirectory(prefix="ddhcd-fault-") as td:
        tmp = Path(td)
        gains = _resolve_gains(gains_path, config, tmp)
        nodes = Nodes(tmp, ctl_bus=ctl_bus, rig_bus=rig_bus, lockstep=False, gains=gains,
                      config=config, reference=None,
                      ctl_limit_s=3 * duration_s + startup_timeout_s + 60,
                      end_after_silence_s=3 * duration_s + startup_timeout_s,
                      extra_rig_args=("--strokes",), startup_timeout_s=startup_timeout_s)
        gw = Gateway(ctl_bus, rig_bus, fault, sample_period_s=ts, on_start=on_start,
                     on_end=on_end)
        gw.start()
        try:
            gw.ready.wait(30)
            if gw.error:
                raise RuntimeError(f"fault gateway: {gw.error}")
            if fault.kind in FLOODS:
                # another node on the bus, at normal priority: the nodes' real-time
                # priority is theirs to use against it, as against any foreign traffic
                floods.append(start_flooder(fault, ctl_bus, fault.window_s))
            t0 = time.monotonic()
            procs["ctl"] = nodes.start_controller()
            procs["rig"] = nodes.start_rig(duration_s)
            watch(procs["rig"])
            rig_rc = None
            limit = time.monotonic() + 3 * duration_s + startup_timeout_s + 60
            while rig_rc is None:
                try:
                    what, arg = events.get(timeout=max(0.0, limit - time.monotonic()))
                except queue.Empty:
                    break
                if what == "restart" and arg == "rig":
                    # the restarted emulator runs what is left of the run, from its sample 0
                    left = duration_s - (fault.start_sample * ts + fault.window_s)
                    procs["rig"] = nodes.start_rig(max(left, 0.5))
                    watch(procs["rig"])
                elif what == "restart":
                    procs["ctl"] = nodes.start_controller()  # as systemd's Restart= would
                elif what == "exit" and arg[0] is procs["rig"] and arg[0].pid not in killed:
                    rig_rc = arg[1]
            gw.stop()
            gw.join(10)
            for fl in floods:  # one bus: what the flooder sent reached both nodes
                out, _ = fl.communicate(timeout=30)
                gw.hits[f"bus:{fault.kind.replace('-', '_')}"] += int((out.split() or [0])[0])
            if rig_rc is None:
                rig_rc = finish(procs["rig"], 1)
            ctl_rc = finish(procs["ctl"], 30, terminate=True)
            wall = time.monotonic() - t0
        finally:
            # whatever failed (a node that did not start, the gateway), nothing is left
            # running: a SCHED_FIFO controller would otherwise wait out its time limit
            gw.stop()
            for p in [*procs.values(), *floods]:
                if p.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(p.pid, signal.SIGCONT)  # a stopped one cannot take SIGTERM
                    finish(p, 5, terminate=True)
        rs, cs = nodes.summaries()
        errs = {"rig": nodes.stderr("rig"), "controller": nodes.stderr("controller")}
    return row(fault, gw.report(), rs, cs, ts=ts, rig_exit=rig_rc, controller_exit=ctl_rc,
               stderr=errs, wall_s=wall, buses=(ctl_bus, rig_bus))


def row(fault: Fault, gw: dict[str, Any], rs: dict[str, Any], cs: dict[str, Any], *,
        ts: float, rig_exit: int, controller_exit: int, stderr: dict[str, str], wall_s: float,
        buses: tuple[str, str]) -> dict[str, Any]:
    """The fault's row: detection (the first reaction of a node whose input the fault
    took, after the first frame it hit), state, rejections, drift, recovery."""
    quiet = {"none", "shutdown", "waiting_for_stream"}
    trans = [(k, st, why, t) for (k, st, why), t in zip(cs["transitions"], cs["transition_t"],
                                                          strict=False)]
    reaction: dict[str, tuple[float, str] | None] = {"controller": None, "rig": None}
    who = DETECTED_BY.get(fault.kind, ("controller", "rig"))
    hit_ctl, hit_rig = gw["first_hit"]["to_ctl"], gw["first_hit"]["to_rig"]
    # a reaction counts if it came in the window (or just after it: a fault in the last
    # sample); what happens later is not this fault's doing
    until = (gw["t_end"] or 0.0) + 2 * ts
    if "controller" in who and hit_ctl is not None:
        reaction["controller"] = next(
            ((t - hit_ctl[0], f"{st} ({why})") for _, st, why, t in trans
             if hit_ctl[0] <= t <= until and st in ("HOLD", "READY") and why not in quiet),
            None)
    if "rig" in who and hit_rig is not None:
        reaction["rig"] = next(((t - hit_rig[0], f"idle ({kind} command)")
                                for _, kind, t in rs["command_events"]
                                if hit_rig[0] <= t <= until), None)
    got = [(r[0], node, r[1]) for node, r in reaction.items() if r is not None]
    first = min(got) if got else None
    from ddhcd_rt.ops.loopback import state_at_stream_end

    end_state = state_at_stream_end(cs)
    # recovered: both ran to the end, and the controller was running again when the
    # stream ended (its last state change before then was back to RUN, or none)
    recovered = rig_exit == 0 and controller_exit == 0 and end_state == "RUN"

    t0 = gw["t_start"] or 0.0
    timeline = sorted(
        [(round((t - t0) * 1e3, 3), "controller", k, f"{st} ({why})")
         for k, st, why, t in trans if -10e-3 <= t - t0 <= 50e-3]
        + [(round((t - t0) * 1e3, 3), "rig", k, f"{kind} command")
           for k, kind, t in rs["command_events"] if -10e-3 <= t - t0 <= 50e-3])[:40]

    # nobody drives: from half a revolution and more after the start (the strokes latched
    # before it run out) to the end of the window, no chamber may pump or motor
    strokes_idle = None
    if fault.kind in DRIFT and gw["start_sample"] is not None and "strokes" in rs:
        k0 = gw["start_sample"] + int(round(SETTLE_S / ts))
        k1 = min(gw["start_sample"] + int(fault.window_s / ts), len(rs["strokes"])) - 1
        strokes_idle = rs["strokes"][k1] - rs["strokes"][k0] if k1 > k0 else None

    def ms(node: str) -> float | None:
        r = reaction[node]
        return None if r is None else round(r[0] * 1e3, 3)

    crashed = [w for w, text in stderr.items() if "Traceback" in text]
    return {
        "fault": fault.kind, "start_sample": gw["start_sample"],
        "detected_by": first[1] if first else None,
        "controller_detection_ms": ms("controller"), "rig_detection_ms": ms("rig"),
        "controller_detection_samples": None if ms("controller") is None
        else round(ms("controller") / (ts * 1e3), 2),
        "rig_detection_samples": None if ms("rig") is None
        else round(ms("rig") / (ts * 1e3), 2),
        "detection_ms": round(first[0] * 1e3, 3) if first else None,
        "detection_samples": round(first[0] / ts, 2) if first else None,
        "state": first[2] if first else f"{end_state} (no state change)",
        "injected": gw["injected"],
        "rejected": {"controller": cs["rejected_frames"], "rig": rs["rejected_frames"]},
        "rejected_total": sum(cs["rejected_frames"].values()) + sum(rs["rejected_frames"].values()),
        "drift_mm": None if fault.kind not in DRIFT or gw["drift_mm"] is None
        else round(gw["drift_mm"], 4),
        "creep_mm": None if fault.kind not in DRIFT or gw["creep_mm"] is None
        else round(gw["creep_mm"], 4),
        "strokes_while_nobody_drives": strokes_idle,
        "max_position_error_mm": round(cs["max_position_error_m"] * 1e3, 3),
        "recovered": recovered, "end_state": end_state, "resyncs": cs.get("resyncs", 0),
        "holds": cs["holds"], "resumes": cs.get("resumes", 0),
        # bumpless: the first command of each return to RUN (|u| of the fractions, 0..1)
        "resume_u_max": cs.get("resume_u_max", 0.0),
        "missing_commands": rs["missing_commands"],
        "deadline_misses": rs["missing_commands"] + cs["deadline_misses"],
        # commands the rig had to idle for while the fault lasted (the rest: the platform's)
        "missed_in_window": sum(1 for _, kind, t in rs["command_events"]
                                if kind in ("missing", "late")
                                and (gw["t_start"] or 0) <= t <= (gw["t_end"] or 0)),
        "controller_compute_us": cs["compute_us"],
        "gain_requests": {k: (cs.get("gain_service") or {}).get(k) for k in
                          ("dropped_frames", "malformed", "transfer_errors", "refused")},
        "late_commands": rs["late_commands"], "bad_commands": rs["bad_commands"],
        "rig_samples": rs["samples"], "samples_run": cs["samples_run"],
        "exits": {"rig": rig_exit, "controller": controller_exit}, "crashed": crashed,
        "log_lines": {w: len(text.splitlines()) for w, text in stderr.items()},
        "gain_log_lines": sum(1 for line in stderr["controller"].splitlines()
                              if "ddhcd_rt.runtime.gain_server:" in line),
        "gateway_error": gw["error"], "wall_s": round(wall_s, 2), "buses": list(buses),
        "params": asdict(fault),
        "timeline_ms": timeline,  # reactions from 10 ms before to 50 ms after the start
        **({"stderr": {k: v[-3000:] for k, v in stderr.items()}} if crashed or not recovered
           else {}),
    }


def run_all(kinds: tuple[str, ...] = KINDS, **kw: Any) -> list[dict[str, Any]]:
    return [run_fault(Fault(kind), **kw) for kind in kinds]


TABLE = (("fault", 17), ("detected_by", 11), ("detection_samples", 9), ("detection_ms", 9),
         ("state", 30), ("rejected_total", 8), ("drift_mm", 8), ("recovered", 9))


def format_table(rows: list[dict[str, Any]]) -> str:
    head = {"detection_samples": "samples", "detection_ms": "ms", "rejected_total": "rejected",
            "detected_by": "detected"}
    lines = ["  ".join(f"{head.get(k, k):<{w}}" for k, w in TABLE)]
    for r in rows:
        lines.append("  ".join(f"{'-' if r[k] is None else r[k]!s:<{w}}" for k, w in TABLE))
    return "\n".join(lines)


if __name__ == "__main__":
    _flood_main(sys.argv[1:])
