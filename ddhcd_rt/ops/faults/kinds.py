"""The fault kinds, one small class each, registered by name (as python-can's interfaces
are): what a kind does to the processes when its window opens and closes, to each frame
on the way, and once per rig sample. The gateway and the runner know no kind by name.

A kind's hooks, all optional:

- ``prepare(run)``: before the nodes start (a flooder process, started ahead);
- ``start(run)`` / ``end(run)``: the window opens / closes (signals, restarts, floods);
- ``opened(gw)``: the gateway opened the window (a detection clock to start);
- ``transform(gw, direction, msg)``: a frame on its way, in the window: the frame to
  forward, or None (dropped, or held back with ``gw.later``);
- ``per_sample(gw)``: once per rig sample in the window (after its SHAFT went through);
- ``observe(gw, frame_id, now)``: every rig frame the gateway decoded;
- ``finish(run, gw)``: after the run (the flooders' counts);
- ``rig_args(ts)``: more arguments for the emulator (a fault in the rig's physics);
- ``reaction(rs, cs, ts)``: the controller's reaction where it is not a change of state:
  (s after the start, what, samples after the start), or None.
"""

from __future__ import annotations

import dataclasses
import random
import signal
from dataclasses import dataclass
from typing import Any, ClassVar

import can

from ddhcd_rt.core.errors import UsageError
from ddhcd_rt.core.timing import BANK_NAMES
from ddhcd_rt.wire import protocol as proto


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
    flood_hz: float = 8000.0     # flood: id 0x000 frames (a saturated 1 Mbit/s bus)
    gain_flood_hz: float = 24000.0  # gain-flood: random GAIN_REQ frames
    chamber: str = "piston:3:lpv-stuck-open"   # chamber: BANK:INDEX:KIND, from the start
    seed: int = 1

    def __post_init__(self) -> None:
        if self.kind not in REGISTRY:
            raise UsageError(f"--fault {self.kind!r}: expected one of {', '.join(KINDS)} "
                             "or all")


REGISTRY: dict[str, type[FaultKind]] = {}


def register(cls: type[FaultKind]) -> type[FaultKind]:
    REGISTRY[cls.name] = cls
    return cls


class FaultKind:
    """The base: a fault that does nothing (each hook a no-op)."""

    name: ClassVar[str]
    detected_by: ClassVar[tuple[str, ...]] = ("controller", "rig")  # whose input it takes
    one_bus: ClassVar[bool] = False        # nothing to change on the way: one bus, no gateway
    nobody_drives: ClassVar[bool] = False  # the controller is gone: how the load holds

    @property
    def hold_s(self) -> float:
        """How long the gateway holds each frame back on purpose (s): the fault's own
        share of a sample's way, not a link's delay."""
        return 0.0

    @property
    def link_share_s(self) -> dict[str, float]:
        """What the fault itself adds to each link of a sample's way (s), by link name
        (``runner.LINK_ALLOWANCE_S``): the gateway's hold on its two hops, by default.
        ``runner.idle_causes`` grants it on top of each link's allowance."""
        return {"gateway_to_controller": self.hold_s, "gateway_to_rig": self.hold_s}

    def __init__(self, fault: Fault) -> None:
        self.f = fault
        self.rng = random.Random(fault.seed)

    def prepare(self, run: Any) -> None: ...
    def start(self, run: Any) -> None: ...
    def end(self, run: Any) -> None: ...
    def opened(self, gw: Any) -> None: ...
    def per_sample(self, gw: Any) -> None: ...
    def observe(self, gw: Any, frame_id: int, now: float) -> None: ...
    def finish(self, run: Any, gw: Any) -> None: ...

    def transform(self, gw: Any, direction: str, msg: can.Message) -> can.Message | None:
        return msg

    def rig_args(self, ts: float) -> tuple[str, ...]:
        return ()

    def reaction(self, rs: dict[str, Any], cs: Any, ts: float
                 ) -> tuple[float, str, int] | None:
        return None


# -- processes ----------------------------------------------------------------------------
@register
class KillPlant(FaultKind):
    """SIGKILL the emulator; at the window's end start a new one (from sample 0)."""

    name, detected_by = "kill-plant", ("controller",)

    def start(self, run: Any) -> None:
        run.kill("rig", signal.SIGKILL)

    def end(self, run: Any) -> None:
        run.restart("rig")

    def observe(self, gw: Any, frame_id: int, now: float) -> None:
        if frame_id == proto.POSITION and not gw.ended:
            # the last frame of a sample: the sample after the last one the killed rig
            # completed is the first missing; the controller's clock starts when it was due
            gw.first_hit["to_ctl"] = (now + gw.ts, gw.k + 1)


class _ControllerGone(FaultKind):
    """Nobody drives the cylinder: the rig's idling is the detection, from the signal."""

    detected_by, nobody_drives = ("rig",), True

    def opened(self, gw: Any) -> None:
        gw.first_hit["to_rig"] = (gw.t_start, gw.k)


@register
class KillController(_ControllerGone):
    """SIGKILL the controller; at the window's end start a new one (as Restart= would)."""

    name = "kill-controller"

    def start(self, run: Any) -> None:
        run.kill("ctl", signal.SIGKILL)

    def end(self, run: Any) -> None:
        run.restart("ctl")


@register
class StallController(_ControllerGone):
    """SIGSTOP the controller, SIGCONT at the window's end."""

    name = "stall-controller"

    @property
    def link_share_s(self) -> dict[str, float]:
        # the stop itself: an answer the controller owed when it was stopped comes that
        # much later, on top of its own deadline
        return {"controller": self.f.window_s}

    def start(self, run: Any) -> None:
        run.kill("ctl", signal.SIGSTOP)

    def end(self, run: Any) -> None:
        run.kill("ctl", signal.SIGCONT)


# -- frames on the way ----------------------------------------------------------------------
@register
class Drop(FaultKind):
    """Drop a fraction of the frames, both ways."""

    name = "drop"

    def transform(self, gw: Any, direction: str, msg: can.Message) -> can.Message | None:
        if self.rng.random() < self.f.fraction:
            gw.hit(direction, "drop", msg.arbitration_id, msg)
            return None
        return msg


@register
class Delay(FaultKind):
    """Deliver every frame ``delay_s`` late, both ways."""

    name = "delay"

    @property
    def hold_s(self) -> float:
        return self.f.delay_s

    def transform(self, gw: Any, direction: str, msg: can.Message) -> can.Message | None:
        gw.later(direction, msg, self.f.delay_s)
        gw.hit(direction, "delay", msg.arbitration_id, msg)
        return None


@register
class Corrupt(FaultKind):
    """Flip one random bit in a fraction of the E2E-protected frames, both ways (frames
    without E2E, the INFO frames, have only the CAN CRC, which a bit error never gets
    past on a real bus)."""

    name = "corrupt"

    def transform(self, gw: Any, direction: str, msg: can.Message) -> can.Message | None:
        fid = msg.arbitration_id
        if fid not in gw.codec.e2e_ids or self.rng.random() >= self.f.fraction:
            return msg
        data = bytearray(msg.data)
        bit = self.rng.randrange(8 * len(data))
        data[bit // 8] ^= 1 << (bit % 8)
        gw.hit(direction, "corrupt", fid)
        return can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False)


@register
class Replay(FaultKind):
    """Every ``replay_every`` samples send again, each way, a frame a node decides with,
    from ``replay_age`` samples before (CRC and counter valid for that time)."""

    name = "replay"

    def per_sample(self, gw: Any) -> None:
        if (gw.k - gw.k_start) % self.f.replay_every:
            return
        for direction, ids in (("to_ctl", proto.SAMPLE_FRAMES), ("to_rig", (proto.VALVE_CMD,))):
            old = gw.recorded(direction, ids, gw.k - self.f.replay_age)
            if old is not None:
                gw.inject(direction, "replay", old)


@register
class Foreign(FaultKind):
    """Every sample, each way, a frame with an id not in the DBC and one with a known id
    and a wrong DLC. Nothing changes: each is rejected where it lands, or dropped by the
    receive filter, and the genuine frames still come."""

    name, detected_by = "foreign", ()

    def per_sample(self, gw: Any) -> None:
        known = {m.frame_id for m in gw.codec.db.messages}
        for direction, wrong in (("to_ctl", proto.PRESSURE), ("to_rig", proto.VALVE_CMD)):
            fid = self.rng.choice([i for i in range(0x001, 0x7FF) if i not in known])
            gw.inject(direction, "unknown_id", can.Message(
                arbitration_id=fid, data=self.rng.randbytes(self.rng.randrange(9)),
                is_extended_id=False))
            length = gw.codec.message(wrong).length
            n = self.rng.choice([i for i in range(9) if i != length])
            gw.inject(direction, "wrong_dlc", can.Message(
                arbitration_id=wrong, data=self.rng.randbytes(n), is_extended_id=False))


# -- another node on the bus -------------------------------------------------------------------
class _Flood(FaultKind):
    """A flooder process on the nodes' one bus, at normal priority (the nodes' real-time
    priority is theirs to use against it, as against any foreign traffic), started ahead
    so the flood begins when the window opens."""

    one_bus = True
    frame_id: ClassVar[int]
    random_data: ClassVar[bool]

    def rate_hz(self) -> float:  # pragma: no cover
        raise NotImplementedError

    def prepare(self, run: Any) -> None:
        from ddhcd_rt.ops.faults.flooder import start_flooder

        self.proc = start_flooder(run.ctl_bus, self.frame_id, self.rate_hz(),
                                  self.f.window_s, self.random_data, self.f.seed)
        run.track(self.proc)

    def start(self, run: Any) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        run.gateway.first_hit["to_ctl"] = (run.gateway.t_start, run.gateway.k)

    def finish(self, run: Any, gw: Any) -> None:
        out, _ = self.proc.communicate(timeout=30)
        gw.hits[f"bus:{self.name.replace('-', '_')}"] += int((out.split() or ["0"])[0])


@register
class Flood(_Flood):
    """Id 0x000 frames (which win every arbitration on a real bus) at ``flood_hz``."""

    name, frame_id, random_data = "flood", 0x000, False

    def rate_hz(self) -> float:
        return self.f.flood_hz


@register
class GainFlood(_Flood):
    """Random 8-byte frames on the gain-request id at ``gain_flood_hz``."""

    name, detected_by = "gain-flood", ()
    frame_id, random_data = proto.GAIN_REQ, True

    def rate_hz(self) -> float:
        return self.f.gain_flood_hz


# -- the rig's physics ---------------------------------------------------------------------
@register
class Chamber(FaultKind):
    """A chamber fault in the emulator's physics from the start sample on (``chamber``,
    BANK:INDEX:KIND as ``--chamber-fault``; default a piston chamber's LPV stuck open):
    nothing on the wire changes. The controller's chamber health monitor is to declare it
    failed and isolate it, staying in RUN; its reaction is the declaration.

    The fault starts no earlier than sample ``EARLIEST_SAMPLE`` (3 s at 2 ms: past the
    monitor's warm-up, with the sine under way); its window is at least ``WINDOW_S``."""

    name, detected_by, one_bus = "chamber", ("controller",), True
    EARLIEST_SAMPLE = 1500
    WINDOW_S = 2.0

    def __init__(self, fault: Fault) -> None:
        from plant_emulator.model import ChamberFault  # a bad text: UsageError, below

        try:
            self.spec = ChamberFault.parse(fault.chamber)
        except ValueError as exc:
            raise UsageError(f"--fault chamber: {exc}") from None
        start = max(fault.start_sample, self.EARLIEST_SAMPLE)
        # the window (the run goes on for it): long enough for the monitor on a loaded
        # machine, which gives up samples the loop needs (each a stroke's length unjudged)
        window = max(fault.window_s, self.WINDOW_S)
        super().__init__(dataclasses.replace(fault, start_sample=start, window_s=window))

    def rig_args(self, ts: float) -> tuple[str, ...]:
        return ("--chamber-fault", f"{self.f.chamber}@{self.f.start_sample * ts:.6f}")

    def reaction(self, rs: dict[str, Any], cs: Any, ts: float
                 ) -> tuple[float, str, int] | None:
        s = self.spec
        k0 = self.f.start_sample
        for e in cs.chambers_failed:
            if (e["bank"], e["index"]) == (BANK_NAMES[s.bank], s.index) and e["sample"] >= k0:
                return ((e["sample"] - k0) * ts,
                        f"RUN ({e['bank']} {e['index']} declared failed, "
                        f"{cs.health or 'isolate'})", int(e["sample"] - k0))
        return None


KINDS = tuple(REGISTRY)
