"""How a commissioning experiment is played and read back: the controller node itself
plays it (``ExperimentNode``: the product's node with ``law.ScriptedLaw`` in place of
the control law) and records it (python-can's .blf, both directions); it ends at once
in the safe state (all idle) on a limit, a hold of the node (a dead peer, a bad or late
frame), or its time limit, and says which. An experiment the node's own hold voided
(not a limit: the rig's state was within them) is played again, at most ``retries``
times (``replayed``); each voided attempt's recording is kept beside the step's,
``NAME.held-N.blf``. ``read_recording`` decodes a recording's rig samples."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import can
import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.errors import CommissionError
from ddhcd_rt.ops.commission.law import Limits, Schedule, ScriptedLaw
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.supervisor import Transition
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import open_bus
from ddhcd_rt.wire.protocol import State

log = logging.getLogger(__name__)
T = TypeVar("T")

TAIL_SAMPLES = 25   # idle samples after an experiment before the node lets go
#: how long an experiment waits for the rig's first sample (s; ``--start-timeout``)
START_TIMEOUT_S = 10.0
RETRIES = 2   # how often an experiment voided by a hold of the node is played again

#: the experiments' node thread: (SCHED_FIFO priority or None, CPU or None), as
#: ``ddhcd run --rt-priority N --cpu C`` (``ddhcd commission`` sets it)
REALTIME: list[int | None] = [None, None]


def _realtime_here() -> None:
    """The real-time settings asked for (``REALTIME``), for the calling thread."""
    prio, cpu = REALTIME
    if prio is not None or cpu is not None:
        from ddhcd_rt.core.rt import realtime_setup

        log.info("real-time: %s", realtime_setup(prio, cpu, lock_memory=False))


def _run_node(node: Any, out: dict[str, Any]) -> None:
    """The node's loop in this thread, with the real-time settings asked for."""
    _realtime_here()
    out["summary"] = node.run()


def in_realtime_thread(fn: Callable[[], T], name: str) -> T:
    """``fn()`` in a thread of its own with the real-time settings asked for: a listener
    that must keep up with the rig's stream (stalled, it loses frames from its socket's
    buffer, and the recording is then not the rig's); its result or its exception.
    ``name``: the thread's."""
    out: dict[str, Any] = {}

    def body() -> None:
        try:
            _realtime_here()
            out["result"] = fn()
        except BaseException as exc:   # handed to the caller's thread
            out["error"] = exc

    th = threading.Thread(target=body, name=name, daemon=True)
    th.start()
    th.join()
    if "error" in out:
        raise out["error"]
    return out["result"]


def play_node(node: ControllerNode, limit_s: float) -> Any:
    """Run ``node`` in a thread of its own (``_run_node``) until it ends, or stop it
    ``limit_s`` + 30 s on; its summary (None if it never ended)."""
    out: dict[str, Any] = {}
    th = threading.Thread(target=_run_node, args=(node, out), name="commission-node",
                          daemon=True)
    th.start()
    th.join(limit_s + 30.0)
    if th.is_alive():
        node.stop()
        th.join(10.0)
    return out.get("summary")


def experiment_limit_s(seconds: float) -> float:
    """An experiment's time limit (wall s): the rig's start, three times its own length
    (a slow machine), and a margin."""
    return START_TIMEOUT_S + 3.0 * seconds + 5.0


class StepFailed(CommissionError):
    """A step ended before its end: a limit, a hold, no rig (the reason says which)."""


def no_rig() -> StepFailed:
    """What a step says when its node never ran a sample (``NoRigWait`` gave up)."""
    return StepFailed("no rig answered on the bus: the controller never ran a sample "
                      f"within {START_TIMEOUT_S:.0f} s (a dead peer, or the wrong bus)")


class NoRigWait:
    """The loop's turns of an experiment node that never saw its first sample: it stops
    ``START_TIMEOUT_S`` after its loop began (no rig answered) instead of waiting out
    the experiment's whole time limit."""

    def __init__(self) -> None:
        self.t_begin: float | None = None

    def expired(self, now: float, started: bool) -> bool:
        if started:
            return False
        if self.t_begin is None:
            self.t_begin = now
        return now - self.t_begin > START_TIMEOUT_S


class ExperimentNode(ControllerNode):
    """The controller node playing a ``ScriptedLaw``: it stops ``TAIL_SAMPLES`` after the
    law is done (played out, or a limit tripped), and ends the experiment on a hold of
    its own once it has begun (the hold already commanded all idle)."""

    def __init__(self, law: ScriptedLaw, params: Params, bus_spec: str, *,
                 record: str | None, limit_s: float) -> None:
        super().__init__(law, lambda: open_bus(bus_spec, receive_ids=proto.CTRL_RECEIVES),
                         hil=params.hil, sample_period_s=params.ddm.sample_period_s,
                         duration_s=limit_s, record=record)
        self.law = law
        self._tail = 0
        self._wait = NoRigWait()

    def _periodic(self, now: float) -> None:
        super()._periodic(now)
        if self._wait.expired(now, self.law.k0 is not None):
            self.stop()

    def _on_transition(self, t: Transition) -> None:
        super()._on_transition(t)
        law = self.law
        if t.state is State.HOLD and law.k0 is not None and law.trip is None:
            law.trip = (t.sample, f"the controller held ({t.reason.name}): a dead peer, a "
                                  "bad or late frame; the experiment ended at the hold")
            law.held = t.reason.name

    def on_sample(self, k: int, f: dict, consecutive: bool = True, age_s: float = 0.0,
                  t_in: float | None = None) -> None:
        super().on_sample(k, f, consecutive, age_s, t_in)
        if self.law.done:
            self._tail += 1
            if self._tail >= TAIL_SAMPLES:
                self.stop()


def replayed(play: Callable[[], ScriptedLaw], record: Path | None, retries: int
             ) -> tuple[ScriptedLaw, list[dict[str, Any]]]:
    """``play()`` (an experiment recording to ``record``), again while its trip is a hold
    of the node (``law.held``: a late or bad frame, a dead peer that came back; not a
    limit, which ends the step), at most ``retries`` times: a hold voids the experiment
    (it ended there, idle), not the rig. Each voided attempt's recording is kept as
    ``NAME.held-N.SUFFIX``. The last attempt's law and the voided ones (sample, why,
    recording), in order."""
    voided: list[dict[str, Any]] = []
    while True:
        law = play()
        if law.k0 is None or law.held is None or law.trip is None or len(voided) >= retries:
            return law, voided
        kept = None
        if record is not None and record.exists():
            kept = record.with_name(f"{record.stem}.held-{len(voided) + 1}{record.suffix}")
            record.replace(kept)
        voided.append({"sample": law.trip[0], "why": law.trip[1],
                       "recording": kept.name if kept else None})
        log.warning("the experiment was voided at sample %d (%s): played again (%d of %d)",
                    law.trip[0], law.held, len(voided), retries)


def run_experiment(params: Params, bus_spec: str, schedule: Schedule, length: int,
                   limits: Limits, record: Path | None, retries: int = 0,
                   node: type[ExperimentNode] | None = None, **node_kw: Any
                   ) -> tuple[ScriptedLaw, list[dict[str, Any]]]:
    """Play ``schedule`` for ``length`` samples on the bus, again after a hold of the
    node (``replayed``, at most ``retries`` times); the law (its trip, the echo) and the
    voided attempts. ``node``: the experiment node's class (``ExperimentNode``, or one
    that does more, given ``node_kw``). Raises StepFailed when no rig ran it (a dead
    peer)."""
    limit_s = experiment_limit_s(length * params.ddm.sample_period_s)
    cls = node or ExperimentNode

    def play() -> ScriptedLaw:
        law = ScriptedLaw(params, schedule, length, limits)
        play_node(cls(law, params, bus_spec, record=str(record) if record else None,
                      limit_s=limit_s, **node_kw), limit_s)
        return law

    law, voided = replayed(play, record, retries)
    if law.k0 is None:
        raise no_rig()
    return law, voided


# -- recordings ---------------------------------------------------------------------------
@dataclass
class Recording:
    """The rig's samples of a recording, decoded: per full sample index k, the
    pressures (Pa), the position (m), what was applied at k-1 (modes), and the
    accumulator readings where one came (Pa)."""

    k: np.ndarray
    p_piston: np.ndarray
    p_rod: np.ndarray
    x: np.ndarray
    applied: np.ndarray          # [n, 2]: modes applied at k - 1 (the echo with k)
    acc: dict[int, tuple[float, float]] = field(default_factory=dict)


def rig_samples(path: Path) -> dict[int, dict[str, Any]]:
    """Every rig sample of a recording (E2E-checked with the DBC), by full sample index:
    ``p`` its pressures (Pa), ``x`` the position (m), ``a`` the echo it carries (modes
    applied at the sample before), ``acc`` the accumulators' reading (Pa) where one came,
    ``rpm`` the shaft speed. Frames that fail the DBC or E2E are left out."""
    codec = proto.Codec()
    rows: dict[int, dict[str, Any]] = {}
    k_full = None
    with can.LogReader(str(path)) as reader:
        for m in reader:
            if m.is_error_frame or m.arbitration_id not in proto.RIG_TO_CTRL:
                continue
            try:
                d = codec.decode(m)
            except proto.FrameError:
                continue
            s = d.signals
            if d.frame_id == proto.SHAFT:
                k16 = int(s["Sample"])
                k_full = k16 if k_full is None else proto.unwrap_sample(k16, k_full + 1)
                rows.setdefault(k_full, {})["rpm"] = float(s["ShaftSpeed"])
            elif k_full is None:
                continue
            elif d.frame_id == proto.PRESSURE:
                rows[k_full]["p"] = (s["PressurePiston"] * 1e5, s["PressureRod"] * 1e5)
            elif d.frame_id == proto.POSITION:
                rows[k_full]["x"] = s["Position"] * 1e-3
                rows[k_full]["a"] = (proto.WIRE_MODE[int(s["AppliedPiston"])],
                                     proto.WIRE_MODE[int(s["AppliedRod"])])
            elif d.frame_id == proto.ACCUMULATOR:
                rows[k_full]["acc"] = (s["AccPressurePiston"] * 1e5,
                                       s["AccPressureRod"] * 1e5)
    return rows


def read_recording(path: Path) -> Recording:
    """A commissioning step's .blf, decoded with the DBC (E2E checked): the samples
    complete in it (SHAFT, PRESSURE, POSITION of one sample)."""
    rows = rig_samples(path)
    acc_low = {k: r["acc"] for k, r in rows.items() if "acc" in r}
    ks = sorted(k for k, r in rows.items() if "p" in r and "x" in r)
    if not ks:
        raise StepFailed(f"{path}: no complete rig sample in the recording")
    return Recording(np.array(ks), np.array([rows[k]["p"][0] for k in ks]),
                     np.array([rows[k]["p"][1] for k in ks]),
                     np.array([rows[k]["x"] for k in ks]),
                     np.array([rows[k]["a"] for k in ks]), acc_low)
