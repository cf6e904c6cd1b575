"""The main job: the controller (``ddhcd run``) and the plant emulator
(``plant-emulator run``) as two OS processes on one bus, a reference run end to end, both
stopped cleanly, and one summary (with the same reference through the offline loop)."""

from __future__ import annotations

import contextlib
import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from ddhcd_rt.config.params import load_params
from ddhcd_rt.control.gains import load
from ddhcd_rt.control.guard import false_detections
from ddhcd_rt.core.rt import cpu_ticks, steal_share
from ddhcd_rt.ops.harness import Nodes, controller_cpu_polls, finish, resolve_gains
from ddhcd_rt.runtime.summary import ControllerSummary, holds_during_stream
from ddhcd_rt.wire.bus import default_bus
from ddhcd_rt.wire.protocol import Codec, bus_load

log = logging.getLogger(__name__)


def loopback(bus: str | None = None, duration_s: float = 10.0, reference: str | None = None,
             lockstep: bool = False, gains_path: str | None = None, config: str | None = None,
             offline: bool = True, extra_rig_args: tuple[str, ...] = (),
             extra_ctl_args: tuple[str, ...] = (),
             startup_timeout_s: float = 900.0, shape: bool = False,
             timing_floor: bool = False,
             watch: Callable[[str], AbstractContextManager[Any]] | None = None,
             rig: dict[str, Any] | None = None,
             stop: threading.Event | None = None) -> dict[str, Any]:
    """One loopback run and its summary (``report``, ``judge``). ``timing_floor``: the
    controller leaves its law out and commands every sample idle (``ddhcd run
    --timing-floor``): the timing figures are then the floor this machine and bus give any
    control law; nothing is tracked, so there is no offline run and no RMS target.
    ``watch(bus)``: a context entered while the nodes run (``ddhcd loopback``'s progress
    line, a passive listener on the bus). ``rig``: the emulated rig's ``sensors``,
    ``seed``, ``specimen`` and ``chamber_fault`` (as ``config.args.add_rig_options``
    parses them); the offline run plays the same rig. ``stop``: once set, the run ends
    before its duration, the rig told to end (SIGTERM) as at its own end (a caller that
    has what it ran the loop for)."""
    why = "given"
    rig_opts = {**RIG_DEFAULTS, **(rig or {})}
    extra_rig_args = (*extra_rig_args, *rig_arguments(rig_opts))
    if shape:
        extra_ctl_args = (*extra_ctl_args, "--shape")
    if timing_floor:
        extra_ctl_args, offline = (*extra_ctl_args, "--timing-floor"), False
    if reference is not None:  # refused here in one line, not by a controller at start
        from ddhcd_rt.control.references import position_reference

        position_reference(load_params(config), reference)
    if bus is None:
        bus, why = default_bus()
    log.info("bus %s (%s)", bus, why)
    with tempfile.TemporaryDirectory(prefix="ddhcd-loopback-") as td:
        tmp = Path(td)
        gains = resolve_gains(gains_path, config, tmp)
        nodes = Nodes(tmp, ctl_bus=bus, rig_bus=bus, lockstep=lockstep, gains=gains,
                      config=config, reference=reference,
                      ctl_limit_s=duration_s * (40 if lockstep else 3) + startup_timeout_s + 60,
                      end_after_silence_s=1.0 if not lockstep else 3.0,
                      extra_ctl_args=extra_ctl_args, extra_rig_args=extra_rig_args,
                      startup_timeout_s=startup_timeout_s)
        t0, ticks0 = time.monotonic(), cpu_ticks()
        with controller_cpu_polls(lockstep) as cpu_latency, \
                (watch(bus) if watch is not None else contextlib.nullcontext()):
            ctl, rig = nodes.start_pair(duration_s)
            if stop is not None:
                # the rig ends at its duration or when told (then as at its own end)
                while rig.poll() is None and not stop.wait(0.05):
                    pass
            rig_rc = finish(rig, duration_s * (40 if lockstep else 3) + 60,
                            terminate=stop is not None and stop.is_set())
            # a lock-step rig ends after the command for the sample after its last came
            # (or its wait for it ran out): the controller has decided every sample it
            # will, and is told to end (SIGTERM: at its loop's next turn) rather than
            # waiting out its silence; in real time it ends on its own silence, 1 s on
            ctl_rc = finish(ctl, 30, terminate=lockstep)
        wall, steal = time.monotonic() - t0, steal_share(ticks0, cpu_ticks())
        rs, cs = nodes.summaries()
        errs = {"rig": nodes.stderr("rig"), "controller": nodes.stderr("controller")}
        out = report(rs, cs, bus=bus, why=why, lockstep=lockstep, duration_s=duration_s,
                     wall_s=wall, stderr=errs, rig_exit=rig_rc, controller_exit=ctl_rc)
        out["controller_cpu_latency"] = cpu_latency
        # the share of the CPUs' time the host took (a VM's steal: the platform's, not
        # the controller's; /proc/stat)
        out["steal_share"] = steal
        if offline:  # with the same gains (a design made for the config lives in tmp)
            out["offline_rms_position_error_m"] = offline_rms(
                config, gains, reference, duration_s, cs.first_run_sample, shape, rig_opts)
    return judge(out)


# the targets of a real-time run: what the controller can hold through the
# platform's stalls, measured on the nodes' own clocks
TARGETS = {"idled_samples": 0, "command_latency_p99_us": 250.0,
           "controller_time_p99_us": 100.0, "rms_vs_offline": 0.02,
           "false_detections": 0}
#: which targets are the run's tracking (the exit code follows them) and which are
#: absolute times of this machine (said, not judged: a VM's floor is above them for any
#: law; the ratios to the floor are the product's measure: ``ddhcd bench --loop``,
#: docs/protocol.md "The law against the floor")
TIMING_TARGETS = ("command_latency_p99_us", "controller_time_p99_us")
#: a share of stolen CPU time above which the verdict says the platform took the run
STEAL_NOTE = 0.05


def report(rs: dict[str, Any], cs: ControllerSummary, *, bus: str, why: str, lockstep: bool,
           duration_s: float, wall_s: float, stderr: dict[str, str], rig_exit: int,
           controller_exit: int) -> dict[str, Any]:
    """One summary of a loopback from the two nodes' own summaries."""
    bl = bus_load(Codec())
    applied = rs.get("applied", {})
    out: dict[str, Any] = {
        "bus": bus, "bus_choice": why, "mode": "lockstep" if lockstep else "realtime",
        "duration_s": duration_s, "wall_s": wall_s,
        "samples": rs["samples"],
        # a sample at which the rig had neither a fresh command nor a plan covering it:
        # every chamber of it idled
        "deadline_misses": applied.get("idled", 0),
        "applied": applied,
        "late_commands": rs["late_commands"], "missing_commands": rs["missing_commands"],
        "bad_commands": rs["bad_commands"],
        "command_latency_us": rs["command_latency_us"],
        "rig_lateness_us": rs["lateness_us"],
        "controller_compute_us": cs.compute_us,
        "controller_compute_phases_us": cs.compute_phases_us,
        # the chamber health monitor's time per sample, after the command (not in the
        # controller's time: off the critical path)
        "controller_health_us": cs.health_us,
        "controller_compute_overruns": cs.compute_overruns,
        "caught_up": cs.caught_up,
        # holds the law tracked, and the resumes that went on from its state (no reset)
        "tracked": cs.tracked, "resumes_warm": cs.resumes_warm,
        # the modelled CAN bus (--bitrate): its load and each id's wait for the wire
        "wire": rs.get("wire"),
        "bus_load": {k: float(v) for k, v in bl["load"].items()},
        "rms_position_error_m": cs.rms_position_error_m,
        "max_position_error_m": cs.max_position_error_m,
        "max_pressure_error_bar": cs.max_pressure_error_bar,
        "rejected_frames": {"controller": cs.rejected_frames, "rig": rs["rejected_frames"]},
        "controller_state": cs.state,
        "controller_state_at_stream_end": cs.state_at_stream_end(),
        "first_run_sample": cs.first_run_sample,
        "transitions": cs.transitions[:20],
        "realtime": [line for line in (stderr["controller"] + stderr["rig"]).splitlines()
                     if "real-time:" in line],
        "rig_exit": rig_exit, "controller_exit": controller_exit,
        "controller": cs.to_dict(), "rig": rs,
        **chamber_report(cs, rs),
    }
    floor = cs.timing_floor
    out["timing_floor"] = floor
    out["law"] = cs.law
    out["worked"] = (rig_exit == 0 and controller_exit == 0 and rs["samples"] > 0
                     and cs.samples_run > 0
                     and (floor or cs.rms_position_error_m is not None))
    out["ok"] = out["worked"]
    if not out["worked"]:
        out["stderr"] = {k: v[-2000:] for k, v in stderr.items()}
    return out


def chamber_report(cs: ControllerSummary, rs: dict[str, Any]) -> dict[str, Any]:
    """What the controller's chamber health monitor declared, against what the rig really
    had: ``false_detections`` are chambers declared with no fault of theirs started by
    then; ``specimen`` and the faults are the rig's."""
    started = {(f["bank"], f["index"]): f["sample"]
               for f in rs.get("chamber_faults_started", [])}
    return {"chambers_failed": cs.chambers_failed,
            "false_detections": false_detections(cs.chambers_failed, started),
            "health": cs.health, "specimen": rs.get("specimen"),
            "chamber_faults": rs.get("chamber_faults", []), "sensors": rs.get("sensors")}


def judge(out: dict[str, Any]) -> dict[str, Any]:
    """The targets of a real-time run, each with its figure and whether it was met;
    ``ok`` becomes false when one was not (``targets_missed`` says which)."""
    if out["mode"] != "realtime":
        return out
    rel = math.nan
    off = out.get("offline_rms_position_error_m")
    rms = out.get("rms_position_error_m")
    if off and rms is not None:   # a run that did not track has no ratio (not "worked")
        rel = abs(rms - off) / off
    figures = {"idled_samples": out["deadline_misses"],
               "command_latency_p99_us": out["command_latency_us"]["p99"],
               "controller_time_p99_us": out["controller_compute_us"]["p99"],
               "rms_vs_offline": rel,
               "false_detections": len(out.get("false_detections") or [])}
    targets = {}
    for name, limit in TARGETS.items():
        v = figures[name]
        # a figure the run could not give (no command timed on a starved run: None, a
        # ratio without an offline run: NaN) is neither met nor missed
        missing = v is None or (isinstance(v, float) and math.isnan(v))
        met = None if missing else v <= limit
        targets[name] = {"value": v, "target": limit, "met": met}
    out["targets"] = targets
    out["targets_missed"] = [n for n, t in targets.items() if t["met"] is False]
    out["ok"] = out["worked"] and not out["targets_missed"]
    return out


#: the rig of a loopback unless told (``config.args.add_rig_options``' defaults)
RIG_DEFAULTS: dict[str, Any] = {"sensors": "default", "seed": 0, "specimen": None,
                                "chamber_fault": []}


def rig_arguments(rig: dict[str, Any]) -> list[str]:
    """``plant-emulator run``'s options for the rig of ``loopback(rig=...)``."""
    out = ["--sensors", rig["sensors"], "--seed", str(rig["seed"])]
    if rig.get("specimen") is not None:
        out += ["--specimen", str(rig["specimen"])]
    for f in rig.get("chamber_fault") or ():
        out += ["--chamber-fault", f]
    return out


def offline_rms(config: str | None, gains_path: str | Path, reference: str | None,
                duration_s: float, start_sample: int | None, shape: bool = False,
                rig: dict[str, Any] | None = None) -> float:
    """The same reference through ``simulate`` (lock-step, no CAN, measurements quantised
    as on the wire) and the same rig, scored over the samples the HIL controller ran."""
    from types import SimpleNamespace

    from ddhcd_rt.ops.simulate import rig_setup, simulate

    params = load_params(config)
    g = load(gains_path, params.fingerprint(), params.ddm.sample_period_s)
    setup = rig_setup(SimpleNamespace(**{**RIG_DEFAULTS, **(rig or {})}), params)
    # the node's health monitor acts only on a chamber it declares failed: without a
    # chamber fault the offline run leaves it out (the same decisions, in half the time)
    r = simulate(params, g, reference, duration_s, start_sample=start_sample or 0,
                 wire=True, shape=shape, rig=setup,
                 health="isolate" if setup.faults else "off")
    # the HIL controller books the error of what its sensors read: compare like with like
    return r.metrics["rms_position_error_run_measured_m"]


# -- what a person reads ------------------------------------------------------------------
#: the exit code of a run that worked and missed a target of its own (the verdict names
#: which): ``ddhcd loopback``'s 0 is "worked and met its targets", 1 "did not work"
MISSED_TARGET_EXIT = 6

_TARGET_TEXT = {"idled_samples": ("idled samples", "", 0),
                "command_latency_p99_us": ("command latency p99", " us", 0),
                "controller_time_p99_us": ("controller time p99", " us", 0),
                "rms_vs_offline": ("RMS against offline", " %", 1),
                "false_detections": ("chambers declared failed that had no fault", "", 0),
                # against a floor run (``--with-floor``, ``ops.loopbench.with_floor``)
                "controller_time_ratio_p50": ("controller time p50 / floor", "", 2),
                "controller_time_ratio_p99": ("controller time p99 / floor", "", 2),
                "command_latency_ratio_p99": ("command latency p99 / floor", "", 2)}


def verdict(out: dict[str, Any]) -> tuple[str, int]:
    """The run in one line and its exit code: ``OK`` (0) when it worked and met its
    tracking targets (no sample idled, RMS within 2 % of offline, no healthy chamber
    declared failed), ``MISSED``
    (``MISSED_TARGET_EXIT``) with each missed target's figure, or ``FAILED`` (1) with why
    it did not work. The absolute timing targets (``TIMING_TARGETS``) are said where
    missed, as this machine's, and leave the exit code alone; so does a host that stole
    more than ``STEAL_NOTE`` of the CPUs' time, which is said too."""
    if not out["worked"]:
        why = [f"{n} exited {out[f'{n}_exit']}" for n in ("rig", "controller")
               if out.get(f"{n}_exit")]
        if not out.get("samples"):
            why.append("the rig ran no sample")
        elif not out.get("controller", {}).get("samples_run"):
            why.append("the controller never ran the law")
        return "FAILED: " + ("; ".join(why) or "no tracking figure"), 1
    missed, timing = [], []
    for name in out.get("targets_missed", []):
        t = out["targets"][name]
        label, unit, nd = _TARGET_TEXT.get(name, (name, "", 3))
        scale = 100.0 if name == "rms_vs_offline" else 1.0
        text = (f"{label} {t['value'] * scale:.{nd}f}{unit} > "
                f"{t['target'] * scale:.{nd}f}{unit}")
        (timing if name in TIMING_TARGETS else missed).append(text)
    notes = []
    if timing:
        notes.append("this machine's timing is over the absolute targets: "
                     + "; ".join(timing))
    steal = out.get("steal_share")
    if steal is not None and steal > STEAL_NOTE:
        notes.append(f"the host took {100 * steal:.0f} % of the CPUs' time (steal)")
    tail = f" ({'; '.join(notes)})" if notes else ""
    if missed:
        return "MISSED: " + "; ".join(missed) + tail, MISSED_TARGET_EXIT
    return "OK: worked and met its targets" + tail, 0


def _us(d: dict[str, float] | None) -> str:
    if not d or d.get("p50") is None or d.get("p99") is None:
        return "-"
    return f"p50 {d['p50']:.0f} us, p99 {d['p99']:.0f} us"


def _counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items()) if v) or "none"


def summary_lines(out: dict[str, Any]) -> list[str]:
    """The run as a person reads it: about ten aligned lines, rounded, with units (the
    whole record is the JSON's). The first line is the verdict."""
    line = [f"{'verdict':10s} {verdict(out)[0]}"]
    add = line.append
    add(f"{'bus':10s} {out['bus']} ({out['bus_choice']})")
    first = out.get("first_run_sample")
    add(f"{'run':10s} {out['duration_s']:g} s {out['mode']}, {out['samples']} samples of "
        f"the rig" + (f", the law from sample {first}" if first is not None else
                      ", the law never ran")
        + (f" ({out['law']})" if out.get("law") and not out.get("timing_floor") else ""))
    a = out.get("applied", {})
    served = [f"fresh {a.get('fresh', 0)}", f"planned {a.get('planned', 0)}",
              f"idled {a.get('idled', 0)}"]
    if a.get("idled_while_the_rig_was_late"):
        served.append(f"(of them {a['idled_while_the_rig_was_late']} while the rig itself "
                      "was late)")
    if a.get("before_a_controller"):
        served.append(f"before the first command {a['before_a_controller']}")
    add(f"{'samples':10s} " + ", ".join(served))
    rms, off = out.get("rms_position_error_m"), out.get("offline_rms_position_error_m")
    if out.get("timing_floor"):
        add(f"{'tracking':10s} none: --timing-floor leaves the law out (the figures below "
            "are this machine's floor)")
    elif rms is not None:
        text = f"RMS {rms * 1e3:.3f} mm"
        if off:
            rel = round(100 * (rms - off) / off, 1) + 0.0   # + 0.0: no "-0.0 %"
            text += f" (offline {off * 1e3:.3f} mm, {rel:+.1f} %)"
        if out.get("max_position_error_m") is not None:
            text += f", max {out['max_position_error_m'] * 1e3:.2f} mm"
        if out.get("max_pressure_error_bar") is not None:
            text += f"; pressure max {out['max_pressure_error_bar']:.1f} bar"
        add(f"{'tracking':10s} {text}")
    health = out.get("controller_health_us") or {}
    add(f"{'latency':10s} command {_us(out.get('command_latency_us'))}; controller "
        f"{_us(out.get('controller_compute_us'))}"
        + (f"; health monitor after it {_us(health)}" if health.get("n") else ""))
    holds = holds_during_stream(out.get("controller", {}).get("transitions", []))
    add(f"{'holds':10s} {_counts(holds)}"
        + (f" (resumed from the tracked law: {out['resumes_warm']})"
           if holds and out.get("resumes_warm") is not None else ""))
    failed = out.get("chambers_failed") or []
    spec = out.get("specimen") or {}
    add(f"{'chambers':10s} " + (", ".join(f"{e['bank']}:{e['index']} failed at {e['t_s']:.2f} s"
                                          for e in failed) or "none declared failed")
        + f" (rig: sensors {out.get('sensors') or 'default'}"
        + (f", specimen {spec.get('source')}" if spec else "")
        + (f", {len(out.get('chamber_faults') or [])} chamber faults"
           if out.get("chamber_faults") else "") + ")")
    rej = out.get("rejected_frames", {})
    add(f"{'rejected':10s} controller: {_counts(rej.get('controller', {}))}; rig: "
        f"{_counts(rej.get('rig', {}))}")
    steal = out.get("steal_share")
    if steal is not None:
        add(f"{'platform':10s} the host took {100 * steal:.1f} % of the CPUs' time "
            "(steal)")
    load = out.get("bus_load", {})
    if load:
        add(f"{'bus load':10s} " + ", ".join(
            f"{100 * v:.0f} % at {float(k) / 1e3:g} kbit/s" for k, v in load.items()))
    add("(the whole record: --json)")
    return line
