"""How a controller is put together, in one place: its control law for a reference
(``make_controller``: ``ddhcd run``, ``ddhcd simulate``, the node bench, the tests), the
gain set it starts with (``startup_gains``) and the node on its bus with its gain service
(``controller_node``). ``ddhcd run`` is this module with its arguments resolved; the
systemd unit, the loopback and the fault runner start ``ddhcd run``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.feedforward import fit_reference
from ddhcd_rt.control.gains import GainSet, read_bytes
from ddhcd_rt.control.law import Controller
from ddhcd_rt.control.references import position_reference
from ddhcd_rt.core.errors import GainError
from ddhcd_rt.runtime.gain_server import gain_service, loop_receive_ids, make_check
from ddhcd_rt.runtime.gain_store import GainStore
from ddhcd_rt.runtime.node import ControllerNode
from ddhcd_rt.runtime.swap import GainSwaps
from ddhcd_rt.wire.bus import open_bus
from ddhcd_rt.wire.protocol import CTRL_RECEIVES

log = logging.getLogger(__name__)

LOCKSTEP_TIMEOUT_S = 2.0  # s: a lock-step rig integrates between samples, at its own pace


def make_controller(params: Params, gains: GainSet, reference: str | None,
                    shape: bool = False, law: str = "auto") -> Controller:
    """The control law for ``reference`` (a name or CSV; None: the config's), which must
    ask no more flow than the banks deliver, or with ``shape`` is played slower until it
    does (``feedforward.fit_reference``; a refusal is a ConfigError naming the limit).
    ``law``: "auto" (the compiled law where it was built, else the pure-Python one),
    "compiled" or "python" (``control.law.Controller``)."""
    ref, fit = fit_reference(params, position_reference(params, reference), shape)
    if fit["time_scale"] != 1.0:
        log.warning("reference shaped: played %.3f times as fast (it asked %.2f of a bank's "
                    "flow)", fit["time_scale"], max(fit["demand"]["piston"],
                                                    fit["demand"]["rod"]))
    return Controller(gains, params.ddm.chambers_per_bank, ref,
                      params.control.rod_pressure_reference_pa, params.ddm.sample_period_s,
                      law=law)


def startup_gains(params: Params, state_dir: str | Path | None, gains_file: str | None
                  ) -> tuple[GainSet, str, GainStore | None]:
    """The gain set a controller starts with, where it came from, and its store: the
    persisted active set of ``state_dir`` (a restart comes back with the last upload),
    else its previous one, else ``gains_file``; each passes the full check
    (``gain_server.make_check``)."""
    check_any = make_check(params)
    store = GainStore(state_dir) if state_dir else None
    if store is not None:
        gains = store.load_active(check_any)
        if gains is not None:
            return gains, "persisted", store
    if not gains_file:
        raise GainError("no gain set: give --gains FILE (the state directory has none)")
    blob = read_bytes(gains_file)  # its refusals name the file
    try:
        return check_any(blob), f"file:{gains_file}", store
    except GainError as exc:
        raise GainError(f"{gains_file}: {exc}") from None


@dataclass(frozen=True)
class RunOptions:
    """How a controller node runs: ``duration_s`` (stop after), ``end_after_silence_s``
    (stop when no frame came for so long once the stream began), ``sample_timeout_s``
    (HOLD after; default ``hil.sample_timeout_samples`` periods, 2 s in lock-step),
    ``lockstep`` (a rig that waits for each command: no deadlines), ``timing_floor``
    (the law left out: every sample idle), ``record`` (a python-can log), ``ready_fd``
    (READY written there), ``health`` (the chamber health monitor: "isolate" a chamber it
    declares failed, only "detect" it, or "off")."""

    duration_s: float | None = None
    end_after_silence_s: float | None = None
    sample_timeout_s: float | None = None
    lockstep: bool = False
    timing_floor: bool = False
    record: str | None = None
    ready_fd: int | None = None
    health: str = "isolate"   # the chamber health monitor: isolate | detect | off


def controller_node(params: Params, ctl: Controller, bus_spec: str, *, source: str,
                    store: GainStore | None, key_file: str | None,
                    opts: RunOptions = RunOptions(),
                    notify: Callable[[str], None] | None = None,
                    watchdog_interval_s: float = 0.5) -> ControllerNode:
    """The controller node for ``ctl`` on ``bus_spec`` with its gain service (uploads
    need the key in ``key_file``; they are checked against the running set's structure
    and persisted in ``store``). The bus opens after the warm-up: no frames queue up (to
    be rejected as stale) while the law and the codec warm."""
    ts = params.ddm.sample_period_s
    swaps = GainSwaps()
    service = gain_service(make_check(params, ctl.g), store, key_file, source, bus_spec,
                           swaps, active=lambda: ctl.g)
    receive_ids = loop_receive_ids(bus_spec, CTRL_RECEIVES)
    timeout = (opts.sample_timeout_s if opts.sample_timeout_s
               else LOCKSTEP_TIMEOUT_S if opts.lockstep else None)
    guard = None
    if opts.health != "off" and not opts.timing_floor:
        from ddhcd_rt.control.guard import ChamberGuard

        guard = ChamberGuard(ctl, params, isolate=opts.health == "isolate")
        service.service.retest = guard.retest   # ddhcd chambers retest
    return ControllerNode(ctl, lambda: open_bus(bus_spec, receive_ids=receive_ids),
                          hil=params.hil, sample_period_s=ts, duration_s=opts.duration_s,
                          end_after_silence_s=opts.end_after_silence_s,
                          timeout_samples=None if timeout is None else timeout / ts,
                          realtime=not opts.lockstep, timing_floor=opts.timing_floor,
                          record=opts.record, notify=notify,
                          watchdog_interval_s=watchdog_interval_s, ready_fd=opts.ready_fd,
                          gain_service=service, swaps=swaps, health=guard)
