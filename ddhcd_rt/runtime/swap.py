"""The hand-off of a new gain set from the gain service's thread to the control loop: the
service asks (``GainSwaps.request``) and waits; the loop takes the request at its next
sample boundary (``take``), adopts the set or fails to, and answers (``SwapRequest``). A
request the loop did not take within its timeout is withdrawn: the running set stays, and
the answer says so. The record of the swaps made is here too (``switches``), read by the
service's status answer and by the controller's summary.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

from ddhcd_rt.core.errors import GainError

SWITCHES_KEPT = 1000  # the swaps made, newest last, in the summary


@dataclass
class SwapRequest:
    """One set to adopt: ``first_sample`` (the first sample decided with it) or ``error``
    (why the loop could not adopt it) once ``done`` is set."""

    gains: Any
    source: str
    done: threading.Event = field(default_factory=threading.Event)
    first_sample: int = -1
    error: str | None = None


class GainSwaps:
    """The mailbox between one gain service and one loop: at most one request pending."""

    def __init__(self) -> None:
        self._pending: SwapRequest | None = None
        self._lock = threading.Lock()
        # each adopted set: sample, id, previous id, source, bump (the largest change of
        # the law's output at the switch, a fraction of a bank's displacement)
        self.switches: list[dict[str, Any]] = []

    @property
    def pending(self) -> bool:
        return self._pending is not None

    def request(self, gains: Any, source: str, timeout_s: float = 5.0) -> int:
        """From the service's thread: have the loop adopt ``gains`` at its next sample
        boundary; the first sample decided with them, or -1 if the loop did not take the
        request within ``timeout_s`` (withdrawn: the running set stays). Raises GainError
        if the loop could not adopt the set."""
        req = SwapRequest(gains, source)
        with self._lock:
            self._pending = req
        if not req.done.wait(timeout_s):
            with self._lock:
                if self._pending is req:  # never taken: withdraw it
                    self._pending = None
                    return -1
            req.done.wait()  # taken just now: the loop is adopting it
        if req.error is not None:
            raise GainError(f"the loop could not adopt set {gains.id}: {req.error}")
        return req.first_sample

    def take(self) -> SwapRequest | None:
        """From the loop: the pending request (now the loop's to answer), or None."""
        with self._lock:
            req, self._pending = self._pending, None
        return req

    def adopted(self, req: SwapRequest, k_first: int, previous: str, bump: float) -> None:
        """The loop adopted ``req``: decisions from sample ``k_first`` on use it."""
        self.switches.append({"sample": k_first, "id": req.gains.id, "previous": previous,
                              "source": req.source, "bump": bump})
        del self.switches[:-SWITCHES_KEPT]
        req.first_sample = k_first
        req.done.set()

    def failed(self, req: SwapRequest, error: str) -> None:
        """The loop could not adopt ``req``; the running set stays."""
        req.error = error
        req.done.set()
