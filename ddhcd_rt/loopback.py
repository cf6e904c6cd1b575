"""The main job: the controller (``ddhcd run``) and the plant emulator
(``plant-emulator run``) as two OS processes on one bus, a reference run end to end, both
stopped cleanly, and one summary (with the same reference through the offline loop)."""

from __future__ import annotations

import json
import math
import os
import select
import subprocess
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path
from typing import Any

from .bus import default_bus
from .gains import GainError, load
from .params import load_params
from .protocol import Codec, bus_load


def default_gains_path() -> Path:
    """The gain file shipped for the default parameters (``ddhcd design`` output)."""
    return Path(str(resources.files("ddhcd_rt").joinpath("data/gains_default.json")))


def _resolve_gains(gains_path: str | None, config: str | None, tmp: Path) -> Path:
    params = load_params(config)
    path = Path(gains_path) if gains_path else default_gains_path()
    try:
        load(path, params.fingerprint(), params.ddm.sample_period_s)
        return path
    except GainError as exc:
        if gains_path:
            raise
        # other parameters than the shipped gains were designed for: design now (offline)
        from .design.lqr import design
        from .gains import dump

        print(f"ddhcd loopback: shipped gains do not fit ({exc}); designing", file=sys.stderr)
        out = tmp / "gains.json"
        dump(design(params), out)
        return out


def rt_args(lockstep: bool, cpu: int) -> list[str]:
    """Real-time settings for a real-time run: each node on its own CPU at SCHED_FIFO 50
    (taken where permitted, reported where not); none for lock-step."""
    if lockstep:
        return []
    return ["--rt-priority", "50", "--cpu", str(cpu % (os.cpu_count() or 1))]


def loopback(bus: str | None = None, duration_s: float = 10.0, reference: str | None = None,
             lockstep: bool = False, gains_path: str | None = None, config: str | None = None,
             offline: bool = True, extra_rig_args: tuple[str, ...] = (),
             extra_ctl_args: tuple[str, ...] = (),
             startup_timeout_s: float = 900.0) -> dict[str, Any]:
    why = "given"
    if bus is None:
        bus, why = default_bus()
    print(f"ddhcd loopback: bus {bus} ({why})", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="ddhcd-loopback-") as td:
        tmp = Path(td)
        gains = _resolve_gains(gains_path, config, tmp)
        common = ["--config", config] if config else []
        ref = ["--reference", reference] if reference else []
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        ctl_cmd = [sys.executable, "-m", "ddhcd_rt.cli", "run", "--bus", bus, "--gains",
                   str(gains), "--summary", str(tmp / "ctl.json"), "--end-after-silence",
                   "1.0" if not lockstep else "3.0",
                   "--duration", str(duration_s * (40 if lockstep else 3) + startup_timeout_s + 60),
                   *common, *ref, *rt_args(lockstep, cpu=1),
                   *(["--sample-timeout", "2.0"] if lockstep else []), *extra_ctl_args]
        rig_cmd = [sys.executable, "-m", "plant_emulator.cli", "run", "--bus", bus,
                   "--lockstep" if lockstep else "--realtime", "--duration", str(duration_s),
                   "--summary", str(tmp / "rig.json"), *common, *rt_args(lockstep, cpu=0),
                   *extra_rig_args]
        t0 = time.monotonic()
        ctl = subprocess.Popen(ctl_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=env)
        # synchronise on the controller's own word that its bus is open
        line = ctl.stdout.readline() if ctl.stdout else ""
        if line.strip() != "READY":
            ctl.kill()
            _, err = ctl.communicate()
            raise RuntimeError(f"controller did not start: {line!r} {err}")
        rig = subprocess.Popen(rig_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=env)
        # the rig says READY once its compiled kernel is loaded (minutes on a slow guest
        # that compiles it for the first time); only then does the run's time limit start
        ready, _, _ = select.select([rig.stdout], [], [], startup_timeout_s)
        if not ready or (rig.stdout and rig.stdout.readline().strip() != "READY"):
            rig.kill()
            ctl.terminate()
            _, err = rig.communicate()
            raise RuntimeError(f"plant emulator did not start: {err[-2000:]}")
        limit = duration_s * (40 if lockstep else 3) + 60
        try:
            rig_out, rig_err = rig.communicate(timeout=limit)
        except subprocess.TimeoutExpired:
            rig.kill()
            rig_out, rig_err = rig.communicate()
        try:
            ctl_out, ctl_err = ctl.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            ctl.terminate()
            ctl_out, ctl_err = ctl.communicate(timeout=10)
        wall = time.monotonic() - t0
        try:
            rs = json.loads((tmp / "rig.json").read_text())
            cs = json.loads((tmp / "ctl.json").read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RuntimeError(f"a node did not report: {exc}\nrig: {rig_err[-2000:]}\n"
                               f"controller: {ctl_err[-2000:]}") from None
    bl = bus_load(Codec())
    out: dict[str, Any] = {
        "bus": bus, "bus_choice": why, "mode": "lockstep" if lockstep else "realtime",
        "duration_s": duration_s, "wall_s": wall,
        "samples": rs["samples"],
        # a command not at the rig when its chamber's decision angle came (late ones are
        # counted there too), plus the controller's own compute overruns
        "deadline_misses": rs["missing_commands"] + cs["deadline_misses"],
        "late_commands": rs["late_commands"], "missing_commands": rs["missing_commands"],
        "bad_commands": rs["bad_commands"],
        "command_latency_us": rs["command_latency_us"],
        "rig_lateness_us": rs["lateness_us"],
        "controller_compute_us": cs["compute_us"],
        "bus_load": {k: float(v) for k, v in bl["load"].items()},
        "rms_position_error_m": cs["rms_position_error_m"],
        "max_position_error_m": cs["max_position_error_m"],
        "max_pressure_error_bar": cs["max_pressure_error_bar"],
        "rejected_frames": {"controller": cs["rejected_frames"], "rig": rs["rejected_frames"]},
        "controller_state": cs["state"], "first_run_sample": cs["first_run_sample"],
        "transitions": cs["transitions"][:20],
        "realtime": [line for line in (ctl_err + rig_err).splitlines() if "real-time:" in line],
        "rig_exit": rig.returncode, "controller_exit": ctl.returncode,
        "controller": cs, "rig": rs,
    }
    if offline:
        out["offline_rms_position_error_m"] = offline_rms(
            config, gains_path, reference, duration_s, cs["first_run_sample"])
    out["ok"] = (rig.returncode == 0 and ctl.returncode == 0 and rs["samples"] > 0
                 and cs["samples_run"] > 0 and not math.isnan(cs["rms_position_error_m"]))
    if not out["ok"]:
        out["stderr"] = {"rig": rig_err[-2000:], "controller": ctl_err[-2000:]}
    return out


def offline_rms(config: str | None, gains_path: str | None, reference: str | None,
                duration_s: float, start_sample: int | None) -> float:
    """The same reference through ``simulate`` (lock-step, no CAN, measurements quantised
    as on the wire), scored over the samples the HIL controller ran."""
    from .simulate import simulate

    params = load_params(config)
    g = load(gains_path or default_gains_path(), params.fingerprint(),
             params.ddm.sample_period_s)
    r = simulate(params, g, reference, duration_s, start_sample=start_sample or 0,
                 wire=True)
    return r.metrics["rms_position_error_run_m"]
