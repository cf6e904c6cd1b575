"""The rig's latch rule as plain calls: which of the controller's commands the rig keeps,
and what it applies at each sample (docs/protocol.md, "What the rig keeps"). No clock, no
bus, no plant: the rig's node (``plant_emulator.rig``) times the samples, counts and
reports; this decides. A rig's firmware implements the same rule.

- A command for sample ``s`` offered for the latch of ``k_next`` is kept only while it
  can still be applied: ``s <= k_next`` (a controller answers the frames of sample k - 1
  with the command for k; one for a later sample is nobody's: ``wrong_sample``) and its
  plan reaches ``k_next`` (else ``stale``). Kept with ``s < k_next``, it is ``late``: too
  late for its own sample, its plan covers those after it.
- At sample k: the fresh command for k; else the newest command whose plan covers k
  (``planned``, at entry k - s); else nothing (``idled``: every chamber idle).
- A counter error drops everything stored, unless it is what lost frames of the one
  controller look like (the counter skipped by as many as the samples did); so does the
  node when the controller's heartbeat is lost (``drop``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from ddhcd_rt.core.timing import IDLE
from ddhcd_rt.wire import protocol as proto


@dataclass(frozen=True)
class Latched:
    """What the rule gives for one sample: the command (None: nothing valid), the entry
    of its plan (0: its own decision), and the source (fresh, planned, idled)."""

    command: proto.Decoded | None
    entry: int
    source: str


class CommandLatch:
    """The commands kept for the samples to come (``pending``: full sample -> command)."""

    def __init__(self) -> None:
        self.pending: dict[int, proto.Decoded] = {}
        self.heard = False   # a command was kept: a controller is there
        # the newest command's full sample and counter (whose counter errors are lost
        # frames, and whose are not)
        self._last: tuple[int, int] | None = None
        self.dropped: Counter[str] = Counter()   # the times all were given up, by why

    def offer(self, d: proto.Decoded, k_next: int) -> tuple[str, int]:
        """A valid VALVE_CMD for the latch of ``k_next`` on: (verdict, its full sample);
        the verdict is ``fresh`` or ``late`` (kept), ``wrong_sample`` or ``stale`` (not)."""
        full = proto.unwrap_sample(int(d.signals["Sample"]), k_next)
        self._last = (full, d.counter)
        if full > k_next:
            return "wrong_sample", full
        if full + int(d.signals["PlanLength"]) <= k_next:
            return "stale", full   # not even its plan reaches a sample still to come
        self.heard = True
        self.pending[full] = d
        return ("late" if full < k_next else "fresh"), full

    def counter_error(self, d: proto.Decoded | None, k_next: int) -> bool:
        """A command refused for its counter (``d``: the refused frame, decoded, if it
        could be). Lost frames of the one controller skip the counter by as many as they
        skip samples: what is stored stays (the plans bridge them). A repeat, or a skip
        that does not match the samples (a second sender, a replay, an injected
        sequence), means the stream cannot be trusted: every stored command goes. True if
        they went."""
        if d is not None and self._last is not None:
            full = proto.unwrap_sample(int(d.signals["Sample"]), k_next)
            ds, dc = full - self._last[0], (d.counter - self._last[1]) & 0xF
            if 1 < ds < 0x10 and dc == ds and full <= k_next:
                self._last = (full, d.counter)
                return False
        self.drop("counter_error")
        return True

    def drop(self, why: str) -> None:
        """Forget every stored command (the samples they covered idle); counted by why."""
        if self.pending:
            self.pending.clear()
            self.dropped[why] += 1

    def choose(self, k: int) -> Latched:
        """The rule for sample k; commands too old to reach any later sample go."""
        out = Latched(None, 0, "idled")
        d = self.pending.get(k)
        if d is not None:
            out = Latched(d, 0, "fresh")
        else:
            for s in sorted((s for s in self.pending if s < k), reverse=True):
                c = self.pending[s]
                if k - s < int(c.signals["PlanLength"]):
                    out = Latched(c, k - s, "planned")
                break  # the newest older command does not reach k: nothing newer does
        for old in [s for s in self.pending if s < k - proto.PLAN_MAX]:
            del self.pending[old]
        return out

    @staticmethod
    def modes(latched: Latched) -> tuple[list[int], int]:
        """The mode of each bank (piston, rod) at the latched entry, and how many entries
        were invalid (that bank idles)."""
        modes, bad = [IDLE, IDLE], 0
        d, j = latched.command, latched.entry
        if d is None:
            return modes, 0
        for bank, key in ((0, f"ModePiston{j}"), (1, f"ModeRod{j}")):
            mode = proto.WIRE_MODE.get(int(d.signals[key]))
            if mode is None:
                bad += 1
            else:
                modes[bank] = mode
        return modes, bad
