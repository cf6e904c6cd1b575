"""Sample assembly: the controller's receive side as a pure class. Frames (already
decoded and E2E-checked) go in; out come events: a complete sample, a sample given up, a
rejection by class, a reason to hold, a restarted stream. No bus, no clock, no state
machine: ``runtime.node`` turns the events into actions (docs/protocol.md, "Controller
states").

A sample is complete with one SHAFT, PRESSURE and POSITION frame of the same number.
SHAFT carries 16 bits of the number, the others 8; both are unwrapped against the sample
expected next.
"""

from __future__ import annotations

from dataclasses import dataclass

from ddhcd_rt.wire import protocol as proto


@dataclass(frozen=True)
class Complete:
    """Sample ``k`` is complete; ``consecutive``: it follows the last one directly;
    ``age_s``: how long ago its last frame was received (s; > 0 when frames queued while
    the loop was away); ``stale``: a frame of it was older than the plans reach (never
    decided on; the law may track it, as it tracks a hold)."""

    k: int
    frames: dict[int, proto.Decoded]
    consecutive: bool
    age_s: float = 0.0
    stale: bool = False


@dataclass(frozen=True)
class GiveUp:
    """Sample ``k`` will not be decided on: the drive idles for sample k + 1."""

    k: int


@dataclass(frozen=True)
class Reject:
    """A frame accepted by E2E but refused for its sample (counted by ``kind``)."""

    kind: str
    detail: str


@dataclass(frozen=True)
class Hold:
    """The stream cannot be trusted for now: hold with ``reason``."""

    reason: str


@dataclass(frozen=True)
class Resync:
    """After a silence the stream began again at ``tag`` (a restarted rig)."""

    last: int
    tag: int


Event = Complete | GiveUp | Reject | Hold | Resync


#: frames queued longer than this (s) are dropped unread: a stall that long leaves no
#: state worth tracking through (a second of samples is 500 law steps to catch up on)
DROP_S = 1.0


class SampleAssembler:
    """Frames -> samples for one stream. ``stale_s``: a frame received longer ago than
    this (the loop was stalled for longer than the command plans reach) is never decided
    on: it is rejected (``stale``, with a hold) and its sample, complete, says so
    (``Complete.stale``: the law tracks it); older than ``drop_s`` it is dropped. A
    younger one is used, and the sample says its age (the node catches up on it)."""

    def __init__(self, stale_s: float, drop_s: float = DROP_S) -> None:
        self.stale_s = stale_s
        self.drop_s = max(drop_s, stale_s)
        self.parts: dict[int, dict[int, proto.Decoded]] = {}
        self._stale: set[int] = set()   # samples in progress with a stale frame
        self.k_last = -1        # the last sample completed or given up (full index)
        self.poison = False     # an E2E failure came between samples: give up the next
        self.silent = False     # no sample for the timeout: a stream may begin again
        self.resyncs = 0
        self.k_shaft = -1       # the sample of the newest SHAFT frame taken

    def full_index(self, d: proto.Decoded) -> int:
        """Full sample index of a frame: SHAFT carries 16 bits, unwrapped against the
        sample expected next; the others 8, unwrapped against the newest SHAFT's sample if
        that is ahead (a node that joins a running stream: its first SHAFT says where the
        stream is, long before a sample completes). Never negative: before any sample the
        reference is 0, and a tag in the upper half of its range (a rig that has run for
        over 65 s, half of the time) would otherwise unwrap to below it, every frame then
        "already past" until the counter wrapped."""
        ref = self.k_last + 1
        if "Sample" in d.signals:
            tag, mod = int(d.signals["Sample"]), 0x10000
        else:
            tag, mod = int(d.signals["SampleLow"]), 0x100
            ref = max(ref, self.k_shaft)
        k = ref + ((tag - ref + mod // 2) % mod) - mod // 2
        return k + mod if k < 0 else k

    def e2e_failure(self) -> list[Event]:
        """A frame failed E2E: the sample it belonged to can no longer be trusted. Give up
        the samples in progress now, or, if none had begun, the next one seen."""
        out: list[Event] = [Hold("e2e_error")]
        if self.parts:
            for k in sorted(self.parts):
                out.append(self._give_up(k))
        else:
            self.poison = True
        return out

    def silence(self) -> None:
        """No sample for the sample timeout: the next SHAFT may start a new stream."""
        self.silent = True

    def frame(self, d: proto.Decoded, age_s: float = 0.0) -> list[Event]:
        """One accepted frame of the stream (``age_s``: how long ago it was received)."""
        if d.frame_id not in proto.SAMPLE_FRAMES:
            return []
        out: list[Event] = []
        k = self.full_index(d)
        if self.silent and d.frame_id == proto.SHAFT and k <= self.k_last:
            # the numbers went back after a silence: the rig began again; follow it
            tag = int(d.signals["Sample"])
            out.append(Resync(self.k_last, tag))
            self.resyncs += 1
            self.parts.clear()
            self._stale.clear()
            k, self.k_last, self.k_shaft = tag, tag - 1, tag
        if age_s > self.stale_s:
            # received longer ago than the plans reach (frames queued while the loop
            # stalled): the rig has idled since; never decided on, a hold
            out += [Reject("stale", f"{d.name} for sample {k} received "
                                    f"{age_s * 1e3:.1f} ms ago"), Hold("late_sample")]
            if age_s > self.drop_s or k <= self.k_last:
                self.parts.pop(k, None)
                self._stale.discard(k)
                self.k_last = max(self.k_last, k)
                return out
            self._stale.add(k)
        if self.poison and k > self.k_last:
            self.poison = False
            out.append(self._give_up(k))
        if k <= self.k_last:
            return [*out, Reject("stale", f"{d.name} for sample {k}, already past "
                                          f"{self.k_last}")]
        if d.frame_id == proto.SHAFT and k > self.k_shaft:
            self.k_shaft = k
        got = self.parts.get(k)
        if got is None:
            # a newer sample began while older ones are incomplete. The one just before may
            # still complete: a CAN bus carries the first frames of sample k (lower ids)
            # ahead of the last of k - 1 when both wait for the wire. Older ones never do.
            out += self._give_up_older(k - 1, f"when {k} began")
            got = self.parts[k] = {}
        if d.frame_id in got:
            return [*out, Reject("wrong_sample", f"second {d.name} for sample {k}")]
        got[d.frame_id] = d
        if len(got) == len(proto.SAMPLE_FRAMES):
            del self.parts[k]
            out += self._give_up_older(k, f"when {k} was complete")
            consecutive = k == self.k_last + 1
            self.k_last = k
            self.silent = False
            stale = k in self._stale
            self._stale.discard(k)
            out.append(Complete(k, got, consecutive, age_s, stale))
        return out

    def _give_up_older(self, k: int, when: str) -> list[Event]:
        """Drop the samples in progress before ``k``: never decided on, and a hold."""
        out: list[Event] = []
        for older in sorted(s for s in self.parts if s < k):
            del self.parts[older]
            self._stale.discard(older)
            out += [Reject("wrong_sample", f"sample {older} incomplete {when}"),
                    Hold("incomplete_sample")]
        return out

    def _give_up(self, k: int) -> GiveUp:
        self.parts.pop(k, None)
        self._stale.discard(k)
        self.k_last = max(self.k_last, k)
        return GiveUp(k)
