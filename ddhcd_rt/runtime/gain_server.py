"""The gain service of a running controller, wired: the services
(``runtime.gain_service``: a pure ``answer(request) -> response``) behind their ISO-TP
transport (``runtime.gain_transport``: rate limits, the guard, a thread of its own), and
the factory a controller is built with (``gain_service``). Uploads never touch the
control loop's thread until the swap: the loop takes a new set at its next sample
boundary (``runtime.swap.GainSwaps``) and the answer says from which sample it decides.

Every write is checked here, off the loop: the MAC, the payload, then every check of
``gains.validate`` and ``model.check_model`` (schema, version, shapes, finite numbers,
fingerprint, the closed loop with the controller's own design model stable). Activation
persists the set first (atomic, the old one kept as previous), then hands it over.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import can

from ddhcd_rt.control.gains import GainSet
from ddhcd_rt.runtime.gain_service import GainService
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.gain_transport import RATE_FRAMES_S, IsoTpTransport
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire import gain_transfer as gp
from ddhcd_rt.wire.bus import filters_in_kernel, open_bus

log = logging.getLogger(__name__)


class GainServer:
    """A gain service on one bus: ``bus`` its own socket (``own_bus``: opened for it), or
    None: shared with the loop, which feeds it (``feed``) and whose bus answers go out on
    (``start``)."""

    def __init__(self, bus: can.BusABC | None, *, key: bytes | None, key_problem: str,
                 store: GainStore | None, check: Callable[[bytes], GainSet],
                 swaps: GainSwaps, active: Callable[[], GainSet], source: str,
                 rate_frames_s: float = RATE_FRAMES_S, own_bus: bool = False) -> None:
        self.service = GainService(key=key, key_problem=key_problem, store=store,
                                   check=check, swaps=swaps, active=active, source=source,
                                   extra=self._transport_counters)
        self.transport = IsoTpTransport(bus, self.service.answer,
                                        rate_frames_s=rate_frames_s, own_bus=own_bus,
                                        shared=bus is None,
                                        on_error=self.service.note_refusal)

    @property
    def shared(self) -> bool:
        """No socket of its own: the loop feeds it the GAIN_REQ frames it receives."""
        return self.transport.shared

    def feed(self, m: can.Message) -> None:
        """From the loop: a GAIN_REQ frame it received (never waits)."""
        self.transport.feed(m)

    def start(self, loop_bus: can.BusABC | None = None) -> None:
        self.transport.start(loop_bus)

    def stop(self) -> None:
        self.transport.stop()

    def info(self) -> dict[str, Any]:
        """The service's report with the transport's counters (the controller's summary
        has it)."""
        return self.service.info()

    def _transport_counters(self) -> dict[str, Any]:
        t = self.transport
        return {"transfer_errors": dict(t.transfer_errors), "dropped_frames": dict(t.dropped)}


def make_check(params: Any, running: GainSet | None = None) -> Callable[[bytes], GainSet]:
    """The full check of a gain set for a controller with ``params``: every check of
    ``gains.parse`` plus ``model.check_model`` against its own design model. With
    ``running`` (the set it runs), a set must also have that set's structure (a swap keeps
    the state layout); without, the model of the set's own structure (a start)."""
    from ddhcd_rt.control.gains import parse
    from ddhcd_rt.control.model import build_model, check_model

    fp, ts = params.fingerprint(), params.ddm.sample_period_s
    models: dict[tuple[str, str, bool], Any] = {}

    def model_for(g: GainSet) -> Any:
        key = (g.kind, g.timing, g.n_p == 6)
        if key not in models:
            models[key] = build_model(params, *key)
        return models[key]

    fixed = None
    if running is not None:
        fixed = model_for(running)
        check_model(running, fixed, params)

    def check(text: bytes) -> GainSet:
        g = parse(text, fp, ts)
        check_model(g, fixed if fixed is not None else model_for(g), params)
        return g

    return check


def gain_service(check: Callable[[bytes], GainSet], store: GainStore | None,
                 key_file: str | None, source: str, bus_spec: str, swaps: GainSwaps,
                 active: Callable[[], GainSet]) -> GainServer:
    """The gain service of a controller on ``bus_spec``: on a socket of its own where the
    kernel filters (receive filter: GAIN_REQ only), else fed by the loop (the loop's
    receive filter must pass GAIN_REQ then: ``loop_receive_ids``); with the key from
    ``key_file`` (a key that cannot be used is said in the log, and uploads are refused
    with that reason). It hands sets to the loop through ``swaps``; ``active``: the
    running set."""
    key, problem = None, "no key file configured"
    if key_file:
        try:
            key = gp.load_key(key_file)
        except gp.KeyFileError as exc:
            problem = str(exc)
    if key is None:
        log.warning("gain uploads refused: %s", problem)
    own = filters_in_kernel(bus_spec)
    bus = open_bus(bus_spec, receive_ids=(gp.GAIN_REQ,)) if own else None
    return GainServer(bus, key=key, key_problem=problem, store=store, check=check,
                      swaps=swaps, active=active, source=source, own_bus=own)


def loop_receive_ids(bus_spec: str, ids: tuple[int, ...]) -> tuple[int, ...]:
    """The loop's receive filter on ``bus_spec`` with a gain service: ``ids``, and GAIN_REQ
    where the service has no socket of its own (no kernel filters: the loop feeds it)."""
    return ids if filters_in_kernel(bus_spec) else (*ids, gp.GAIN_REQ)
