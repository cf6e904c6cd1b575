"""Real-time settings of a loop process: SCHED_FIFO, locked memory, a pinned CPU, and a
CPU wake-up latency limit (the kernel's PM QoS, as cyclictest sets it).

Each is taken when the process is permitted to (root, CAP_SYS_NICE, CAP_IPC_LOCK, or a
systemd unit granting them) and reported in one line either way; nothing here is fatal.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import ctypes.util
import os
import struct
from collections.abc import Callable, Iterator

MCL_CURRENT, MCL_FUTURE = 1, 2
CPU_LATENCY_DEV = "/dev/cpu_dma_latency"
_latency_fd: list[int] = []   # the PM QoS request: it lasts while the descriptor is open


def hold_cpu_latency(us: int, dev: str = CPU_LATENCY_DEV) -> str:
    """Ask the kernel's PM QoS to keep every CPU out of idle states whose exit latency
    is over ``us`` microseconds, for as long as this process lives (the descriptor stays
    open; the kernel drops the request when it closes), as cyclictest does. At 0 an idle
    CPU polls instead of halting: a woken loop does not wait for its CPU to come back
    (on a virtual machine a halted vCPU is given back to the host, and the loop's first
    ~100 us after a wake-up ran at a fifth of its speed: docs/protocol.md, "Why the
    loop's time"). The price: idle CPUs spin, which a dedicated controller PC pays
    anyway (``idle=poll``, tuned's latency-performance). Returns what was obtained."""
    if us < 0:
        raise ValueError(f"cpu latency {us} us: must be >= 0")
    try:
        fd = os.open(dev, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        return f"CPU latency not limited ({dev}: {exc.strerror or exc})"
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as exc:
        os.close(fd)
        return f"CPU latency not limited ({dev}: {exc.strerror or exc})"
    for old in _latency_fd:  # one request per process: the new one replaces the old
        os.close(old)
    _latency_fd[:] = [fd]
    return f"CPU wake-up latency <= {us} us"


CPU_RESUME_LATENCY = "/sys/devices/system/cpu/cpu{cpu}/power/pm_qos_resume_latency_us"
_restore: dict[str, str] = {}   # per-CPU files written, and what they held before


def hold_cpu_resume_latency(cpu: int, us: int, path: str = CPU_RESUME_LATENCY) -> str:
    """The same limit for one CPU (the loop's own), through its PM QoS resume latency in
    sysfs, put back as it was when the process exits (``atexit``: a normal end or
    SIGTERM; a SIGKILL leaves the CPU polling, which costs power, and a process started
    after it takes that for the value to put back: a service sets the file at boot
    instead, docs/operations.md; ``cpu_latency_held`` for a parent's block). At 0
    (the file's ``n/a``) that CPU polls when idle, the others halt as before: on this
    guest a vCPU that never halts is taken away by the host more often, so a rig
    emulator sharing the machine runs later when its CPU polls too (docs/protocol.md)."""
    if us < 0:
        raise ValueError(f"cpu latency {us} us: must be >= 0")
    f = path.format(cpu=cpu)
    try:
        with open(f) as fh:
            before = fh.read().strip()
        with open(f, "w") as fh:
            fh.write("n/a" if us == 0 else str(us))  # the file's 0 means no limit
    except OSError as exc:
        return f"CPU {cpu} latency not limited ({f}: {exc.strerror or exc})"
    if not _restore:
        atexit.register(release_cpu_resume_latency)
    _restore.setdefault(f, before)
    return f"CPU {cpu} wake-up latency <= {us} us"


@contextlib.contextmanager
def cpu_latency_held(cpu: int, us: int, path: str = CPU_RESUME_LATENCY) -> Iterator[str]:
    """``hold_cpu_resume_latency`` for the block (what it obtained, as the value), put
    back when the block ends: for a process that runs the loop in a child (``ddhcd
    loopback``), so that a killed child cannot leave its CPU polling."""
    got = hold_cpu_resume_latency(cpu, us, path)
    try:
        yield got
    finally:
        release_cpu_resume_latency()


def release_cpu_resume_latency() -> None:
    """Put back what ``hold_cpu_resume_latency`` changed."""
    while _restore:
        f, before = _restore.popitem()
        try:
            with open(f, "w") as fh:
                fh.write(before)
        except OSError:
            pass  # gone or no longer ours to write: nothing to put back


def realtime_setup(priority: int | None = 50, cpu: int | None = None,
                   lock_memory: bool = True, cpu_latency_us: int | None = None) -> str:
    """Apply what is permitted; return a one-line description of what was obtained.
    ``cpu_latency_us``: the limit of the CPU the loop is pinned to
    (``hold_cpu_resume_latency``), or of every CPU for a loop not pinned
    (``hold_cpu_latency``); None: leave the CPUs' idle states alone."""
    got = []
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            got.append(f"SCHED_FIFO {priority}")
        except (PermissionError, OSError) as exc:
            got.append(f"no SCHED_FIFO ({exc.strerror or exc}): default scheduling")
    if cpu is not None:
        try:
            if cpu < (os.cpu_count() or 1):
                os.sched_setaffinity(0, {cpu})
                got.append(f"pinned to CPU {cpu}")
            else:
                got.append(f"CPU {cpu} does not exist: not pinned")
        except OSError as exc:
            got.append(f"not pinned ({exc.strerror})")
    if lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            got.append("memory locked")
        else:
            got.append(f"memory not locked ({os.strerror(ctypes.get_errno())})")
    if cpu_latency_us is not None:
        pinned = os.sched_getaffinity(0) == {cpu} if cpu is not None else False
        got.append(hold_cpu_resume_latency(cpu, cpu_latency_us) if pinned and cpu is not None
                   else hold_cpu_latency(cpu_latency_us))
    return ", ".join(got)


def current_scheduling() -> str:
    """What the process has without asking (e.g. given by systemd's CPUSchedulingPolicy=)."""
    pol = os.sched_getscheduler(0)
    name = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(pol, "SCHED_OTHER")
    prio = os.sched_getparam(0).sched_priority
    cpus = sorted(os.sched_getaffinity(0))
    return (f"{name} {prio}" if prio else name) + f", CPUs {cpus} (none requested)"


def announce_ready(fd: int | None) -> None:
    """Tell whoever started this process that it is ready (its bus is open, its start-up
    work done): one line ``READY`` on the file descriptor it passed (``--ready-fd``), then
    the descriptor is closed. Stdout stays for the command's result."""
    if fd is None:
        return
    try:
        os.write(fd, b"READY\n")
    finally:
        os.close(fd)


def await_start(fd: int, stopped: Callable[[], bool], poll_s: float = 0.1) -> bool:
    """Wait for the go of whoever started this process (``--start-fd``): one byte on
    descriptor ``fd``, which is then closed. A supervisor that starts several processes at
    once (their start-ups overlap) waits for each one's READY, then starts their loops
    together. False, without a go, when the descriptor closes empty (the supervisor went
    away: nothing to run for) or ``stopped()`` turns true (a SIGTERM meanwhile; looked at
    every ``poll_s`` s)."""
    import select

    try:
        while not stopped():
            ready, _, _ = select.select([fd], [], [], poll_s)
            if ready:
                return os.read(fd, 1) != b""
        return False
    finally:
        os.close(fd)


def cpu_ticks(path: str = "/proc/stat") -> tuple[int, int] | None:
    """(steal, total) clock ticks of all CPUs since boot, from the kernel's ``cpu`` line
    (user nice system idle iowait irq softirq steal ...); None where there is none. Steal
    is the time the hypervisor ran something else while this guest's vCPU wanted to
    run: the platform taking the machine away, which no program here can help."""
    try:
        with open(path) as fh:
            fields = fh.readline().split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    ticks = [int(v) for v in fields[1:9]]
    return ticks[7], sum(ticks)


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None
                ) -> float | None:
    """The share (0..1) of the CPUs' time between two ``cpu_ticks`` that the host
    stole; None without both."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])
