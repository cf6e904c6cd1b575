"""The fault runner (``ddhcd loopback --fault KIND``): one real-time loopback with the
nodes on two buses joined by the gateway (or on one bus, for the floods), the fault of
one kind in one window, and the row that says who noticed it and how fast, the state it
led to, what was rejected, how far the cylinder moved while nobody drove it, and whether
the run recovered (docs/operations.md, "Fault injection")."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import random
import re
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ddhcd_rt.core.errors import UsageError
from ddhcd_rt.ops.faults.gateway import SETTLE_S, Gateway
from ddhcd_rt.ops.faults.kinds import REGISTRY, Fault, FaultKind
from ddhcd_rt.runtime.summary import ControllerSummary
from ddhcd_rt.wire import protocol as proto
from ddhcd_rt.wire.bus import default_bus, parse, vcan_available

log = logging.getLogger(__name__)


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
            raise UsageError(f"--fault on {bus} needs a second bus {other} for the rig side "
                             f"(ip link add dev {other} type vcan && ip link set up {other})")
        return bus, f"socketcan:{other}", why
    raise UsageError(f"--fault: cannot pair {bus!r} with a second bus; use udp_multicast:GROUP "
                     "or socketcan:vcanN")


def default_bus_udp() -> tuple[str, str]:
    group = f"239.255.{random.randint(0, 255)}.{random.randint(1, 253)}"
    return f"udp_multicast:{group}", "fault runs need two buses: udp multicast on this host"


class Run:
    """What a fault kind acts on while the run goes: the node processes (signals, a restart
    as systemd's ``Restart=`` would do one), extra processes to clean up, the gateway."""

    def __init__(self, nodes: Any, ctl_bus: str, rig_bus: str) -> None:
        self.nodes, self.ctl_bus, self.rig_bus = nodes, ctl_bus, rig_bus
        self.procs: dict[str, subprocess.Popen] = {}
        self.extra: list[subprocess.Popen] = []
        self.killed: set[int] = set()
        self.events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.gateway: Gateway | None = None

    def kill(self, who: str, sig: int) -> None:
        if sig == signal.SIGKILL:
            self.killed.add(self.procs[who].pid)
        os.kill(self.procs[who].pid, sig)

    def restart(self, who: str) -> None:
        self.events.put(("restart", who))

    def track(self, proc: subprocess.Popen) -> None:
        self.extra.append(proc)

    def watch(self, p: subprocess.Popen) -> None:
        threading.Thread(target=lambda: self.events.put(("exit", (p, p.wait()))),
                         daemon=True).start()

    def cleanup(self) -> None:
        """Nothing left running, whatever failed: a SCHED_FIFO controller would otherwise
        wait out its time limit."""
        from ddhcd_rt.ops.harness import finish

        for p in [*self.procs.values(), *self.extra]:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGCONT)  # a stopped one cannot take SIGTERM
                finish(p, 5, terminate=True)


def run_fault(fault: Fault, bus: str | None = None, duration_s: float = 3.0,
              gains_path: str | None = None, config: str | None = None,
              startup_timeout_s: float = 900.0) -> dict[str, Any]:
    """One real-time loopback with ``fault``; its row of the table."""
    from ddhcd_rt.config.params import load_params
    from ddhcd_rt.ops.harness import Nodes, controller_cpu_polls, finish, resolve_gains

    kind: FaultKind = REGISTRY[fault.kind](fault)
    if kind.one_bus:  # nothing to change on the way: one bus, a watching gateway
        ctl_bus, why = (bus, "given") if bus else default_bus_udp()
        if not bus and vcan_available("vcan0"):
            ctl_bus, why = "socketcan:vcan0", "vcan0 is up"
        rig_bus = ctl_bus
    else:
        ctl_bus, rig_bus, why = bus_pair(bus)
    params = load_params(config)
    ts = params.ddm.sample_period_s
    log.info("fault %s: controller on %s, rig on %s (%s)", fault.kind, ctl_bus, rig_bus, why)
    with tempfile.TemporaryDirectory(prefix="ddhcd-fault-") as td:
        tmp = Path(td)
        gains = resolve_gains(gains_path, config, tmp)
        nodes = Nodes(tmp, ctl_bus=ctl_bus, rig_bus=rig_bus, lockstep=False, gains=gains,
                      config=config, reference=None,
                      ctl_limit_s=3 * duration_s + startup_timeout_s + 60,
                      end_after_silence_s=3 * duration_s + startup_timeout_s,
                      extra_rig_args=("--strokes", *kind.rig_args(ts)),
                      startup_timeout_s=startup_timeout_s)
        run = Run(nodes, ctl_bus, rig_bus)
        gw = run.gateway = Gateway(ctl_bus, rig_bus, kind, sample_period_s=ts,
                                   on_start=lambda: kind.start(run),
                                   on_end=lambda: kind.end(run))
        # the controller's CPU polls while the nodes run (docs/protocol.md, "The halt")
        with controller_cpu_polls(lockstep=False):
            gw.start()
            try:
                gw.ready.wait(30)
                if gw.error:
                    raise RuntimeError(f"fault gateway: {gw.error}")
                kind.prepare(run)
                t0 = time.monotonic()
                # the rig runs until the run has had its samples and the controller has
                # been back in RUN for RECOVERY_S after the window (a restarted node
                # takes seconds to start on a slow machine: a fixed duration ran out
                # before it was up); its own limit only backs that up
                rig_limit = 3 * duration_s + startup_timeout_s
                run.procs["ctl"], run.procs["rig"] = nodes.start_pair(rig_limit)
                run.watch(run.procs["rig"])
                rig_rc = None
                ended_rig = False
                limit = time.monotonic() + 3 * duration_s + 2 * startup_timeout_s + 60
                while rig_rc is None:
                    try:
                        what, arg = run.events.get(
                            timeout=min(0.05, max(0.0, limit - time.monotonic())))
                    except queue.Empty:
                        if time.monotonic() >= limit:
                            break
                        if not ended_rig and _enough(gw, duration_s, ts):
                            ended_rig = True   # a normal end: SIGTERM, then its summary
                            run.procs["rig"].terminate()
                        continue
                    if what == "restart" and arg == "rig":
                        # the restarted emulator counts from its sample 0 again
                        run.procs["rig"] = nodes.start_rig(rig_limit)
                        run.watch(run.procs["rig"])
                    elif what == "restart":
                        run.procs["ctl"] = nodes.start_controller()
                    elif what == "exit" and arg[0] is run.procs["rig"] and \
                            arg[0].pid not in run.killed:
                        rig_rc = arg[1]
                gw.stop()
                gw.join(10)
                kind.finish(run, gw)
                if rig_rc is None:
                    rig_rc = finish(run.procs["rig"], 1)
                ctl_rc = finish(run.procs["ctl"], 30, terminate=True)
                wall = time.monotonic() - t0
            finally:
                gw.stop()
                run.cleanup()
        rs, cs = nodes.summaries()
        errs = {"rig": nodes.stderr("rig"), "controller": nodes.stderr("controller")}
    return row(kind, gw.report(), rs, cs, ts=ts, margin_s=params.hil.valve_margin_s,
               horizon=params.hil.plan_horizon, rig_exit=rig_rc, controller_exit=ctl_rc,
               stderr=errs, wall_s=wall, buses=(ctl_bus, rig_bus))


RECOVERY_S = 0.5   # s of samples the rig runs after the controller is back in RUN
GIVE_UP_S = 60.0   # s of samples after which a window that never opened, or a controller
#                    never back in RUN after it, ends the run (the row then says so)


def _enough(gw: Gateway, duration_s: float, ts: float) -> bool:
    """Whether the run may end: the rig's samples of ``duration_s`` seen, the window over
    and the controller back in RUN for ``RECOVERY_S`` of samples since; or ``GIVE_UP_S``
    of samples with the window never opened, or since it closed without that much RUN
    (a controller back now and then, held again each time, on a starved machine: the row
    then says not recovered rather than the run going on to the rig's own limit)."""
    if gw.t_start is None:
        return gw.shafts * ts >= duration_s + GIVE_UP_S
    if not gw.ended:
        return False
    if (gw.shafts - gw.shafts_at_end) * ts >= GIVE_UP_S:
        return True
    after = gw.samples_after_recovery
    return after is not None and gw.shafts * ts >= duration_s and after * ts >= RECOVERY_S


#: what each link of a sample's way may take (s), beyond the fault's own hold: the rig's
#: SHAFT to the gateway, the gateway on to the controller, the controller's answer (its
#: own deadline: one period less the valve margin, ``None`` here), the gateway on to the
#: rig. Kept, they bring a command to the rig 1.3 ms before the cut of the last sample
#: its plan covers, at a 3 ms hold each way (docs/operations.md, "Fault injection")
LINK_ALLOWANCE_S: dict[str, float | None] = {
    "rig": 1e-3, "gateway_to_controller": 1e-3, "controller": None, "gateway_to_rig": 1e-3}
IDLE_CAUSES = ("ignored", "within_allowance", "fault", *LINK_ALLOWANCE_S)


def idle_causes(idled: list[int], passages: dict[str, dict[int, list[float]]], *,
                t0: float, ts: float, margin_s: float, horizon: int,
                share_s: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Why the rig idled each sample of ``idled`` (while on time itself): no command
    whose plan covers it had reached the rig by its cut (t0 + k T_s - ``margin_s``).

    - ``ignored``: one had been forwarded by then: the rig did not apply it (a fault of
      the latch rule; never the platform's);
    - else the way of the command with the most time (k - ``horizon`` + 1, answering the
      SHAFT of the sample before it), link by link against ``LINK_ALLOWANCE_S``, each
      link's time less the fault's own share of it, ``share_s`` (s by link: the
      gateway's hold of a delay, the stop of a stalled controller;
      ``FaultKind.link_share_s``): the link that overran its allowance most (a stall of
      that process: the platform's), ``fault`` when the fault itself took a frame of
      it, and ``within_allowance`` when every link kept its allowance and the command
      still came too late: the plans do not reach as far as they must (a short plan, a
      hold or a stop beyond their reach).

    ``passages``: the gateway's record (``Gateway.passages``). Returns the count per
    cause and, per link, the longest it took (ms, less the fault's share) on the way of
    an idled sample."""
    share = dict(share_s or {})
    if set(share) - set(LINK_ALLOWANCE_S):
        raise ValueError(f"share_s: links are {', '.join(LINK_ALLOWANCE_S)}, not "
                         f"{', '.join(sorted(set(share) - set(LINK_ALLOWANCE_S)))}")
    allow = {k: (ts - margin_s if v is None else v) for k, v in LINK_ALLOWANCE_S.items()}
    to_ctl, to_rig = passages.get("to_ctl", {}), passages.get("to_rig", {})
    causes = dict.fromkeys(IDLE_CAUSES, 0)
    worst = dict.fromkeys(LINK_ALLOWANCE_S, 0.0)
    nan3 = [math.nan] * 3
    for k in idled:
        cut = t0 + k * ts - margin_s
        if any(rec[1] <= cut and k - c < rec[2]
               for c in range(k - proto.PLAN_MAX + 1, k + 1)
               if (rec := to_rig.get(c & 0xFFFF)) is not None):
            causes["ignored"] += 1
            continue
        c = k - horizon + 1
        sh, cm = to_ctl.get((c - 1) & 0xFFFF, nan3), to_rig.get(c & 0xFFFF, nan3)
        legs = {"rig": sh[0] - (t0 + (c - 1) * ts),
                "gateway_to_controller": sh[1] - sh[0],
                "controller": cm[0] - sh[1],
                "gateway_to_rig": cm[1] - cm[0]}
        if math.isnan(cm[0]) and not math.isnan(sh[1]):
            # never answered: a controller that was away past the sample answers none of
            # the samples it missed (it catches up on them): away until its next answer,
            # less the period a controller back in time may wait for the next SHAFT
            legs["controller"] = _next_answer(to_rig, c, sh[1]) - sh[1] - ts
            del legs["gateway_to_rig"]  # no command of this sample on the way on
        over = {}
        for name, dt in legs.items():
            if math.isnan(dt):  # the way ends here: never sent, or the fault took it
                over[name] = math.inf
                break
            dt -= share.get(name, 0.0)   # the fault's own share is not the link's
            over[name] = dt - allow[name]
            worst[name] = max(worst[name], dt * 1e3)
        name, dt = max(over.items(), key=lambda kv: kv[1])
        if dt == math.inf and name in ("gateway_to_controller", "gateway_to_rig"):
            name = "fault"  # came in, not on: the fault dropped (or spoilt) it
        causes["within_allowance" if dt <= 0 else name] += 1
    return {"causes": causes, "worst_link_ms": {k: round(v, 3) for k, v in worst.items()}}


def _next_answer(to_rig: dict[int, list[float]], c: int, after: float,
                 within: int = 5000) -> float:
    """When the controller's first command after sample ``c``'s came in to the gateway
    (a monotonic s after ``after``); inf if none within ``within`` samples."""
    for j in range(c + 1, c + within):
        rec = to_rig.get(j & 0xFFFF)
        if rec is not None and rec[0] > after:
            return rec[0]
    return math.inf


def row(kind: FaultKind, gw: dict[str, Any], rs: dict[str, Any], cs: ControllerSummary, *,
        ts: float, margin_s: float, horizon: int, rig_exit: int, controller_exit: int,
        stderr: dict[str, str], wall_s: float, buses: tuple[str, str]) -> dict[str, Any]:
    """The fault's row: detection (the first reaction of a node whose input the fault
    took, after the first frame it hit), state, rejections, drift, recovery."""
    quiet = {"none", "shutdown", "waiting_for_stream"}
    trans = [(k, st, why, t) for (k, st, why), t in zip(cs.transitions, cs.transition_t,
                                                          strict=False)]
    reaction: dict[str, tuple[float, str, int] | None] = {"controller": None, "rig": None}
    fault = kind.f
    who = kind.detected_by
    hit_ctl, hit_rig = gw["first_hit"]["to_ctl"], gw["first_hit"]["to_rig"]
    # a reaction counts if it came in the window (or just after it: a fault in the last
    # sample); what happens later is not this fault's doing
    until = (gw["t_end"] or 0.0) + 2 * ts
    # every hold of the controller in the window, by reason (its first reaction may be
    # another's: a machine that stalls the stream holds it on the timeout first)
    holds_in_window = sorted({why for k, st, why, t in trans
                              if hit_ctl is not None and hit_ctl[0] <= t <= until
                              and st == "HOLD"})
    # the controller's state when the fault first hit it (a machine that stalled the
    # stream may have had it holding already: then there is no change to react with)
    at_hit = None if hit_ctl is None else next(
        (f"{st} ({why})" for k, st, why, t in reversed(trans) if t < hit_ctl[0]), None)
    if "controller" in who and hit_ctl is not None:
        reaction["controller"] = next(
            ((t - hit_ctl[0], f"{st} ({why})", k - hit_ctl[1]) for k, st, why, t in trans
             if hit_ctl[0] <= t <= until and st in ("HOLD", "READY") and why not in quiet),
            None)
    if "rig" in who and hit_rig is not None:
        # the rig's reaction: the first sample it latched without a fresh command (its
        # plan, or idle), or a command it refused as late or bad; a sample it idled while
        # it was itself late is the machine's stall of the rig, not a reaction to the
        # fault (a CI run saw 17 of them in the corrupt window and took one as the state).
        # By the sample: the first such latch of a sample after the one the first hit
        # command answered (a command the machine had made late already was latched
        # around before the gateway even took it: on a slow day the first event after
        # the hit by time came 3 samples on)
        reaction["rig"] = next(((max(0.0, t - hit_rig[0]), RIG_REACTION[kind],
                                 k - hit_rig[1])
                                for k, kind, t in rs["command_events"]
                                if k > hit_rig[1] and t <= until and kind != "idled_late"),
                               None)
    # a reaction that is not a change of state (a chamber declared failed)
    own = kind.reaction(rs, cs, ts)
    if own is not None:
        reaction["controller"] = own
    # from the first sample without a fresh command, how many the plans covered before
    # the rig idled (the horizon, for a controller that is gone)
    t_s, t_e = gw["t_start"] or 0.0, gw["t_end"] or 0.0
    window = [(k, kind) for k, kind, t in rs["command_events"] if t_s <= t <= t_e + 2 * ts]
    first_gap = next((k for k, kind in window if kind in ("planned", "idled", "idled_late")),
                     None)
    first_idle = next((k for k, kind in window if kind in ("idled", "idled_late")), None)
    got = [(r[0], node, r[1]) for node, r in reaction.items() if r is not None]

    def stream(node: str) -> int | None:
        """The reaction's sample less the sample the fault first hit: how far into the
        sample stream the node noticed it, whatever the platform's stalls did to the
        wall time (a node stalled 4 ms still reacts at the first frame it takes). The
        rig's, less the samples in between that it idled while itself over a period late
        (the machine had it away: it could not react at those)."""
        r = reaction[node]
        if r is None:
            return None
        if node == "rig" and hit_rig is not None:
            k_hit, k_react = hit_rig[1], hit_rig[1] + int(r[2])
            away = {k for k, kind, _ in rs["command_events"]
                    if kind == "idled_late" and k_hit < k < k_react}
            return int(r[2]) - len(away)
        return int(r[2])

    first = min(got) if got else None

    end_state = cs.state_at_stream_end()
    # recovered: both ran to the end, and after the window the controller ran (its
    # heartbeat said RUN) for RECOVERY_S of the rig's samples; ``end_state`` says how the
    # stream ended (a machine that stalls the nodes may hold the controller again on a
    # late sample now and then, and it comes back: the platform's stalls, not this fault)
    after = gw.get("samples_after_recovery")
    recovered = (rig_exit == 0 and controller_exit == 0 and after is not None
                 and after * ts >= RECOVERY_S)

    t0 = gw["t_start"] or 0.0
    timeline = sorted(
        [(round((t - t0) * 1e3, 3), "controller", k, f"{st} ({why})")
         for k, st, why, t in trans if -10e-3 <= t - t0 <= 50e-3]
        + [(round((t - t0) * 1e3, 3), "rig", k, RIG_REACTION[kind])
           for k, kind, t in rs["command_events"] if -10e-3 <= t - t0 <= 50e-3])[:40]

    # nobody drives: from half a revolution and more after the start (the strokes latched
    # before it run out) to the end of the window, no chamber may pump or motor
    strokes_idle = None
    if kind.nobody_drives and gw["start_sample"] is not None and "strokes" in rs:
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
        # the same in the sample stream (the reaction's sample less the one first hit)
        "controller_detection_stream_samples": stream("controller"),
        "rig_detection_stream_samples": stream("rig"),
        "detection_ms": round(first[0] * 1e3, 3) if first else None,
        "detection_samples": round(first[0] / ts, 2) if first else None,
        "state": first[2] if first else f"{end_state} (no state change)",
        # each node's own first reaction (``state`` is the first of the two: on a machine
        # that stalls one node the other may react first)
        "controller_reaction": None if reaction["controller"] is None
        else reaction["controller"][1],
        "rig_reaction": None if reaction["rig"] is None else reaction["rig"][1],
        "controller_holds_in_window": holds_in_window,
        "controller_state_at_hit": at_hit,
        "injected": gw["injected"],
        "rejected": {"controller": cs.rejected_frames, "rig": rs["rejected_frames"]},
        "rejected_total": sum(cs.rejected_frames.values()) + sum(rs["rejected_frames"].values()),
        "drift_mm": None if not kind.nobody_drives or gw["drift_mm"] is None
        else round(gw["drift_mm"], 4),
        "creep_mm": None if not kind.nobody_drives or gw["creep_mm"] is None
        else round(gw["creep_mm"], 4),
        "strokes_while_nobody_drives": strokes_idle,
        "max_position_error_mm": None if cs.max_position_error_m is None
        else round(cs.max_position_error_m * 1e3, 3),
        "recovered": recovered, "end_state": end_state,
        "chambers_failed": cs.chambers_failed,
        # what the chamber health monitor had to judge from: the samples it gave up (the
        # loop behind) and the controller's time then; a starved run's figures
        "health_skipped": cs.health_skipped, "steal_share": cs.steal_share,
        "run_samples_after_window": after, "resyncs": cs.resyncs,
        "holds": cs.holds, "resumes": cs.resumes, "resumes_warm": cs.resumes_warm,
        "tracked": cs.tracked,
        # bumpless: the first command of each return to RUN (|u| of the fractions, 0..1)
        "resume_u_max": cs.resume_u_max,
        "missing_commands": rs["missing_commands"],
        "applied": rs["applied"],
        # the samples the rig idled (no command, no plan): the loop's deadline misses
        "deadline_misses": rs["applied"]["idled"],
        # in the window: samples the plans covered, samples idled (the rest: the platform's)
        "planned_in_window": sum(1 for _, kind in window if kind == "planned"),
        "idled_in_window": sum(1 for _, kind in window if kind == "idled"),
        # idled while the rig itself was over a period late (its own stall, the platform's)
        "idled_late_in_window": sum(1 for _, kind in window if kind == "idled_late"),
        # and why each sample of idled_in_window was idled: the link that made it late
        # (with a gateway between the nodes: one bus has nobody to note a sample's way)
        "idle_causes": None if kind.one_bus else idle_causes(
            [k for k, what in window if what == "idled"], gw.get("passages", {}),
            t0=rs.get("t0", 0.0), ts=ts, margin_s=margin_s, horizon=horizon,
            share_s=kind.link_share_s),
        "planned_before_idle": None if first_gap is None or first_idle is None
        else first_idle - first_gap,
        "controller_compute_us": cs.compute_us,
        "gain_requests": {k: (cs.gain_service or {}).get(k) for k in
                          ("dropped_frames", "malformed", "transfer_errors", "refused")},
        "late_commands": rs["late_commands"], "bad_commands": rs["bad_commands"],
        "rig_samples": rs["samples"], "samples_run": cs.samples_run,
        "exits": {"rig": rig_exit, "controller": controller_exit}, "crashed": crashed,
        "log_lines": {w: len(text.splitlines()) for w, text in stderr.items()},
        # the gain service's lines (its modules: the wiring, the service, the transport,
        # the store)
        "gain_log_lines": sum(1 for line in stderr["controller"].splitlines()
                              if GAIN_LOG.search(line)),
        "gateway_error": gw["error"], "wall_s": round(wall_s, 2), "buses": list(buses),
        "params": asdict(fault),
        "timeline_ms": timeline,  # reactions from 10 ms before to 50 ms after the start
        **({"stderr": {k: v[-3000:] for k, v in stderr.items()}} if crashed or not recovered
           else {}),
    }


#: a log line of the gain service (any of its modules)
GAIN_LOG = re.compile(r"\bddhcd_rt\.runtime\.gain_(server|service|transport|store): ")

RIG_REACTION = {"planned": "plan (no fresh command)", "idled": "idle (no valid command)",
                "idled_late": "idle (the rig itself late)",
                "late": "plan (late command)", "bad": "idle (bad command)"}

TABLE = (("fault", 17), ("detected_by", 11), ("detection_samples", 9), ("detection_ms", 9),
         ("state", 30), ("rejected_total", 8), ("drift_mm", 8), ("recovered", 9))


def format_table(rows: list[dict[str, Any]]) -> str:
    head = {"detection_samples": "samples", "detection_ms": "ms", "rejected_total": "rejected",
            "detected_by": "detected"}
    lines = ["  ".join(f"{head.get(k, k):<{w}}" for k, w in TABLE)]
    for r in rows:
        lines.append("  ".join(f"{'-' if r[k] is None else r[k]!s:<{w}}" for k, w in TABLE))
    return "\n".join(lines)
