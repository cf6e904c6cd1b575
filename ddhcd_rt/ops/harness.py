"""The two processes of a run on a bus, and what starting and ending them takes: the
controller (``ddhcd run``) and the plant emulator (``plant-emulator run``), each started
with ``--ready-fd`` and waited for until it says READY (``spawn_ready``), ended with a
deadline (``finish``), their stderr kept in files and their summaries read back
(``Nodes``); the gain file of a run (``resolve_gains``); each node of a real-time run on
a CPU of its own (``rt_args``, ``controller_cpu_polls``). The loopback
(``ops.loopback``) and the fault runner (``ops.faults``) stand on it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import select
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from ddhcd_rt.config.args import LOG_NAMES_ENV
from ddhcd_rt.config.params import default_params, load_params
from ddhcd_rt.control.gains import default_gains_path, load
from ddhcd_rt.core.paths import NO_KEY
from ddhcd_rt.runtime.summary import ControllerSummary

log = logging.getLogger(__name__)


def resolve_gains(gains_path: str | None, config: str | None, tmp: Path) -> Path:
    """The gain file of a run: the one given (checked against the parameters), else the
    shipped one when the parameters are the defaults' drive and design, else a design
    made now for them (a config that changes only the LQR weights changes the gains too,
    though the shipped set would still load)."""
    params = load_params(config)
    if gains_path:
        load(gains_path, params.fingerprint(), params.ddm.sample_period_s)
        return Path(gains_path)
    default = default_params()
    if params.fingerprint() == default.fingerprint() and params.control == default.control:
        return default_gains_path()
    from ddhcd_rt.control.gains import dump
    from ddhcd_rt.design.lqr import design

    log.info("the config changes the drive or its design: designing gains for it")
    out = tmp / "gains.json"
    dump(design(params), out)
    return out


CTL_CPU, RIG_CPU = 1, 0   # each node of a real-time run on its own CPU (where there are two)


def node_cpu(cpu: int) -> int:
    return cpu % (os.cpu_count() or 1)


def rt_args(lockstep: bool, cpu: int) -> list[str]:
    """Real-time settings for a real-time run: each node on its own CPU at SCHED_FIFO 50
    (taken where permitted, reported where not); none for lock-step."""
    if lockstep:
        return []
    return ["--rt-priority", "50", "--cpu", str(node_cpu(cpu))]


def controller_cpu_polls(lockstep: bool) -> contextlib.AbstractContextManager[str | None]:
    """For a real-time run, the controller's CPU kept from halting while the block runs
    (PM QoS 0 us on that CPU alone: the loop woke slow after every halt, and with the
    rig's CPU polling too the host took that one away more; docs/protocol.md, "The
    halt"); held by this process, so a killed controller cannot leave it polling. Its
    value: what was obtained (None for lock-step)."""
    if lockstep:
        return contextlib.nullcontext()
    from ddhcd_rt.core.rt import cpu_latency_held

    return cpu_latency_held(node_cpu(CTL_CPU), 0)


class Nodes:
    """The controller and plant-emulator processes of one loopback: commands, start (each
    waits for the process's own READY line), and their stderr, kept in files (a pipe that
    nobody reads while a node logs a burst of faults would block that node)."""

    def __init__(self, tmp: Path, *, ctl_bus: str, rig_bus: str, lockstep: bool, gains: Path,
                 config: str | None, reference: str | None, ctl_limit_s: float,
                 end_after_silence_s: float, extra_ctl_args: tuple[str, ...] = (),
                 extra_rig_args: tuple[str, ...] = (), startup_timeout_s: float = 900.0
                 ) -> None:
        self.tmp = tmp
        common = ["--config", config] if config else []
        ref = ["--reference", reference] if reference else []
        # each log line with its module (the fault runner counts the gain service's)
        self.env = dict(os.environ, PYTHONUNBUFFERED="1", **{LOG_NAMES_ENV: "1"})
        self.startup_timeout_s = startup_timeout_s
        # -P: the working directory not first on sys.path, so that a node started from a
        # source checkout runs the installed package (with its compiled law), not the
        # checkout's tree beside it
        self.ctl_cmd = [sys.executable, "-P", "-m", "ddhcd_rt.cli", "run", "--bus", ctl_bus,
                        "--gains", str(gains), "--summary", str(tmp / "ctl.json"),
                        "--end-after-silence", str(end_after_silence_s),
                        "--duration", str(ctl_limit_s), *common, *ref,
                        *rt_args(lockstep, cpu=CTL_CPU),
                        *(["--lockstep"] if lockstep else []),
                        # no key unless one is given: a run here does not depend on the
                        # machine's /etc/ddhcd/gain.key (ddhcd run's default)
                        *([] if "--key" in extra_ctl_args else ["--key", NO_KEY]),
                        *extra_ctl_args]
        self.rig_cmd = [sys.executable, "-P", "-m", "plant_emulator.cli", "run", "--bus", rig_bus,
                        "--lockstep" if lockstep else "--realtime",
                        "--summary", str(tmp / "rig.json"), *common,
                        *rt_args(lockstep, cpu=RIG_CPU), *extra_rig_args]
        self.starts = {"controller": 0, "rig": 0}

    def _err(self, who: str) -> Any:
        self.starts[who] += 1
        return open(self.tmp / f"{who}-{self.starts[who]}.err", "w")

    def stderr(self, who: str) -> str:
        return "".join((self.tmp / f"{who}-{i}.err").read_text()
                       for i in range(1, self.starts[who] + 1))

    def start_controller(self) -> subprocess.Popen:
        """Start the controller and wait for its READY (bus open, gains checked)."""
        return self._start("controller", self.ctl_cmd)

    def start_rig(self, duration_s: float) -> subprocess.Popen:
        """Start the emulator; it says READY once its compiled kernel is loaded (minutes on
        a slow guest that compiles it for the first time); only then does the run's time
        limit start."""
        return self._start("rig", [*self.rig_cmd, "--duration", str(duration_s)])

    def start_pair(self, rig_duration_s: float) -> tuple[subprocess.Popen, subprocess.Popen]:
        """Start the controller and the emulator at once, their start-ups overlapping
        (each takes a second here, minutes where the kernel compiles), wait for both
        READYs, then give the rig its go (``--start-fd``): its first sample goes out once
        the controller listens, as when the rig is started after it. (controller, rig);
        neither is left running if one does not start."""
        go_r, go_w = os.pipe()
        procs: dict[str, subprocess.Popen] = {}
        try:
            reads = {}
            with self._err("controller") as err:
                procs["controller"], reads["controller"] = spawn(
                    self.ctl_cmd, stdout=err, stderr=err, env=self.env)
            with self._err("rig") as err:
                procs["rig"], reads["rig"] = spawn(
                    [*self.rig_cmd, "--duration", str(rig_duration_s), "--start-fd",
                     str(go_r)], pass_fds=(go_r,), stdout=err, stderr=err, env=self.env)
            t_end = time.monotonic() + self.startup_timeout_s
            for who in ("controller", "rig"):
                if not read_ready(reads.pop(who), max(0.0, t_end - time.monotonic())):
                    raise RuntimeError(f"{who} did not start: {self.stderr(who)[-2000:]}")
            os.write(go_w, b"\n")
            return procs["controller"], procs["rig"]
        except BaseException:
            for proc in procs.values():
                proc.kill()
                proc.wait()
            for r in reads.values():
                os.close(r)
            raise
        finally:
            os.close(go_r)
            os.close(go_w)

    def _start(self, who: str, cmd: list[str]) -> subprocess.Popen:
        with self._err(who) as err:
            proc, ok = spawn_ready(cmd, stdout=err, stderr=err, env=self.env,
                                   timeout_s=self.startup_timeout_s)
        if not ok:
            proc.kill()
            proc.wait()
            raise RuntimeError(f"{who} did not start: {self.stderr(who)[-2000:]}")
        return proc

    def summaries(self) -> tuple[dict[str, Any], ControllerSummary]:
        """The rig's summary and the controller's, as the nodes wrote them at their end."""
        try:
            rs = json.loads((self.tmp / "rig.json").read_text())
            cs = ControllerSummary.from_dict(json.loads((self.tmp / "ctl.json").read_text()))
        except (OSError, ValueError) as exc:
            raise RuntimeError(f"a node did not report: {exc}\n"
                               f"rig: {self.stderr('rig')[-2000:]}\n"
                               f"controller: {self.stderr('controller')[-2000:]}") from None
        return rs, cs


def spawn_ready(cmd: list[str], *, timeout_s: float, **popen: Any
                ) -> tuple[subprocess.Popen, bool]:
    """Start a node with ``--ready-fd`` on a pipe of its own and wait, at most
    ``timeout_s``, for its READY; (process, whether it said READY in time). Its stdout
    and stderr are the caller's to choose (``popen``)."""
    proc, r = spawn(cmd, **popen)
    return proc, read_ready(r, timeout_s)


def spawn(cmd: list[str], *, pass_fds: tuple[int, ...] = (), **popen: Any
          ) -> tuple[subprocess.Popen, int]:
    """Start a node with ``--ready-fd`` on a pipe of its own (and ``pass_fds`` too);
    (process, the pipe's read end for :func:`read_ready`)."""
    r, w = os.pipe()
    try:
        proc = subprocess.Popen([*cmd, "--ready-fd", str(w)], pass_fds=(w, *pass_fds),
                                **popen)
    except BaseException:
        os.close(r)
        raise
    finally:
        os.close(w)
    return proc, r


def read_ready(r: int, timeout_s: float) -> bool:
    """Whether the node said READY on ``r`` within ``timeout_s`` s; ``r`` is closed."""
    got = b""
    t_end = time.monotonic() + timeout_s
    try:
        while b"\n" not in got and (rem := t_end - time.monotonic()) > 0:
            ready, _, _ = select.select([r], [], [], rem)
            if not ready:
                break
            chunk = os.read(r, 64)
            if not chunk:  # closed without READY: the process ended or failed
                break
            got += chunk
    finally:
        os.close(r)
    return got.strip() == b"READY"


def finish(proc: subprocess.Popen, timeout_s: float, *, terminate: bool = False) -> int:
    """Wait for a node to end (SIGTERM first if ``terminate``); kill it past the time."""
    if terminate and proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


class CpuBurner:
    """``--stress`` (``ddhcd loopback``, ``ddhcd bench --loop``): one CPU-bound process on
    the core the controller does not use (CPU 0, where the emulator runs), at normal
    priority, for as long as the block. What CPU time it got is reported (proof that the
    core was loaded)."""

    def __init__(self, on: bool) -> None:
        self.on = on
        self.proc: subprocess.Popen | None = None
        self.info: dict | None = None

    def __enter__(self) -> dict | None:
        if not self.on:
            return None
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "import os; os.sched_setaffinity(0, {0})\n"
             "x = 0\nwhile True: x = (x * 1103515245 + 12345) & 0xFFFFFFFF"])
        self.t0 = time.monotonic()
        self.info = {"burner_pid": self.proc.pid, "burner_cpu": 0}
        return self.info

    def __exit__(self, *exc: object) -> None:
        if self.proc is None or self.info is None:
            return
        with open(f"/proc/{self.proc.pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        tick = os.sysconf("SC_CLK_TCK")
        cpu_s = (int(fields[11]) + int(fields[12])) / tick  # utime + stime
        wall = time.monotonic() - self.t0
        self.proc.kill()
        self.proc.wait()
        self.info.update({"burner_cpu_s": cpu_s, "wall_s": wall,
                          "burner_share_of_its_core": cpu_s / wall if wall else 0.0})
