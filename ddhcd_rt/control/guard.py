"""The chamber health monitor wired to a control law: ``ChamberGuard`` runs
``health.ChamberHealth`` after each step and acts on what it declares, isolating a failed
chamber from the law's modulators (or, with ``isolate=False``, only reporting it) and
probing it every so many revolutions to see whether it delivers again; and
``false_detections``, a run's declarations against the faults that really started
(docs/control.md, "Chamber health")."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.health import ChamberHealth, Failure, stroke_profiles
from ddhcd_rt.core.timing import BANK_NAMES


class ChamberGuard:
    """The health monitor wired to a controller: after each step, the update, and for a
    chamber declared failed its isolation (``isolate``; False: detect and report only, the
    ``--no-isolation`` comparison), and every ``probe_revs`` revolutions a probe: the
    chamber may stroke once more; a probe that delivers is followed by another in the next
    revolution, and ``probes`` of them in a row (``ChamberHealth``) bring it back.
    ``retest()`` (any thread) asks for a probe of the failed chambers at the next sample."""

    def __init__(self, ctl, params: Params, *, isolate: bool = True, probe_revs: int = 50,
                 **health_kw) -> None:
        self.ctl = ctl
        self.health = ChamberHealth(params, stroke_profiles(params), **health_kw)
        self.isolating = isolate
        self.n = self.health.n
        self.probe_every = probe_revs * self.n
        self._next_probe: dict[tuple[int, int], int] = {}
        self._followed: dict[tuple[int, int], int] = {}   # good probes already followed
        self._retest: deque = deque()   # (bank or None, index or None) from other threads

    def after_step(self, k: int, p_piston: float, p_rod: float, x: float,
                   applied: tuple[int, int], p_acc: tuple[float, float] | None = None,
                   defer: bool = False) -> list[Failure]:
        """The measurement of sample k, the modes applied at k and the accumulator
        pressures if a reading came with sample k, after the step of k (``defer``: the
        caller is short of time, ``ChamberHealth.update``)."""
        events = self.health.update(k, p_piston, p_rod, x, applied, p_acc, defer)
        for e in events:
            if self.isolating:
                self.ctl.isolate(e.bank, e.index, not e.recovered)
            if e.recovered:
                self._next_probe.pop((e.bank, e.index), None)
            else:
                self._next_probe[(e.bank, e.index)] = k + self.probe_every
        while self._retest:
            want = self._retest.popleft()
            for key in self._next_probe:
                if want[0] in (None, key[0]) and want[1] in (None, key[1]):
                    self._next_probe[key] = k
        good = self.health.good
        for key in self._next_probe:
            g = int(good[key])
            if g > self._followed.get(key, 0):   # a probe delivered: the next one now
                self._next_probe[key] = k
            self._followed[key] = g
        if self.isolating:
            for key, due in self._next_probe.items():
                if k >= due:   # a revolution in which its slot may take a stroke
                    self.ctl.probe(key[0], key[1], k + self.n + 1)
                    self._next_probe[key] = k + self.probe_every
        return events

    def retest(self, bank: int | None = None, index: int | None = None
               ) -> list[dict[str, object]]:
        """Ask for a probe of the failed chambers (of ``bank``, and ``index``; None: all)
        at the next sample, from any thread (``ddhcd chambers retest``); returns those it
        applies to as of now."""
        self._retest.append((bank, index))
        return [e for e in self.failed
                if bank in (None, BANK_NAMES.index(str(e["bank"])))
                and index in (None, e["index"])]

    @property
    def mode(self) -> str:
        """"isolate" or "detect" (``--no-isolation``)."""
        return "isolate" if self.isolating else "detect"

    @property
    def failed(self) -> list[dict[str, object]]:
        """The chambers declared failed and not recovered, with their declaration."""
        last: dict[tuple[int, int], Failure] = {}
        for e in self.health.events:
            last[(e.bank, e.index)] = e
        return [e.as_dict() for e in last.values() if not e.recovered]

    def failed_masks(self) -> tuple[int, int]:
        """Per bank, bit i set when chamber i is failed (CTRL_INFO's FailedPiston/Rod)."""
        f = self.health.failed
        return (sum(1 << int(i) for i in np.flatnonzero(f[0])),
                sum(1 << int(i) for i in np.flatnonzero(f[1])))


def false_detections(declared: list[dict[str, Any]], started: dict[tuple[str, int], int]
                     ) -> list[dict[str, Any]]:
    """Of the chambers ``declared`` failed ({bank, index, sample, ...}), those that had no
    fault by then: ``started`` maps (bank name, index) to the sample its fault started."""
    return [e for e in declared
            if (e["bank"], e["index"]) not in started
            or e["sample"] < started[(e["bank"], e["index"])]]
