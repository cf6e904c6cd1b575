"""What the controller needs when it runs as a service: its settings file
(``/etc/ddhcd/controller.toml``), the state directory (``/var/lib/ddhcd``), the upload
key (a systemd credential or a root-only file) and the systemd notifier.

Paths follow systemd's conventions and can be overridden for tests: ``--etc DIR`` (or
``$CONFIGURATION_DIRECTORY``), ``--state-dir DIR`` (or ``$STATE_DIRECTORY``),
``--key FILE`` (or ``$CREDENTIALS_DIRECTORY/gain-key``, else ``/etc/ddhcd/gain.key`` when
it exists: the file ``ddhcd gains upload`` signs with by default).
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ddhcd_rt.config.args import LAWS
from ddhcd_rt.config.params import ConfigError
from ddhcd_rt.control.references import NAMES as REFERENCE_NAMES
from ddhcd_rt.core.paths import DEFAULT_KEY, NO_KEY

SETTINGS_FILE = "controller.toml"
# key -> (type, meaning); a key not listed here is refused with its name
SETTINGS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "bus": (str, "INTERFACE:CHANNEL, e.g. socketcan:can0"),
    "gains": (str, "gain file used while the state directory has no active set"),
    "config": (str, "drive parameters (TOML)"),
    "reference": (str, "reference name or CSV file"),
    "key": (str, "gain-upload key file (root-only); the systemd credential wins"),
    "state_dir": (str, "where the active and previous gain sets are kept"),
    "rt_priority": (int, "SCHED_FIFO priority of the loop (0: leave the scheduler alone)"),
    "cpu": (int, "CPU to pin the loop to"),
    "cpu_latency_us": (int, "CPU wake-up latency limit while the loop runs (PM QoS; 0: poll)"),
    "law": (str, "the control law: auto, compiled or python"),
}


def read_settings(etc: str | Path | None) -> dict[str, Any]:
    """``controller.toml`` from ``etc`` (or $CONFIGURATION_DIRECTORY); {} without either.
    Relative paths in it are relative to that directory."""
    d = etc or os.environ.get("CONFIGURATION_DIRECTORY")
    if not d:
        return {}
    path = Path(d) / SETTINGS_FILE
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from None
    out: dict[str, Any] = {}
    for k, v in raw.items():
        if k not in SETTINGS:
            raise ConfigError(f"{path}: unknown key {k!r} (known: {', '.join(SETTINGS)})")
        typ, what = SETTINGS[k]
        if not isinstance(v, typ) or isinstance(v, bool):
            raise ConfigError(f"{path}: {k} must be {typ.__name__} ({what}), got {v!r}")
        if k in ("rt_priority", "cpu", "cpu_latency_us") and v < 0:
            raise ConfigError(f"{path}: {k} must be >= 0 ({what}), got {v!r}")
        if k == "law" and v not in LAWS:
            raise ConfigError(f"{path}: law must be {', '.join(LAWS[:-1])} or {LAWS[-1]}, "
                              f"got {v!r}")
        if k == "cpu" and v >= (os.cpu_count() or 1):
            raise ConfigError(f"{path}: cpu {v}: this machine has CPUs "
                              f"0..{(os.cpu_count() or 1) - 1}")
        is_path = k in ("gains", "config", "key", "state_dir") or (
            k == "reference" and v not in REFERENCE_NAMES)  # else a CSV file
        if is_path and not Path(v).is_absolute():
            v = str(Path(d) / v)
        out[k] = v
    return out


def key_path(cli: str | None, settings: dict[str, Any],
             default: str = DEFAULT_KEY) -> str | None:
    """The upload key the controller checks with: ``--key FILE`` (``none``: no key),
    else systemd's credential ``gain-key``, else the settings' ``key``, else ``default``
    (the same file ``ddhcd gains upload`` signs with) when it exists. None: no key, the
    controller refuses every upload (and says so)."""
    cred = os.environ.get("CREDENTIALS_DIRECTORY")
    if cli:
        return None if cli == NO_KEY else cli
    if cred and (Path(cred) / "gain-key").exists():
        return str(Path(cred) / "gain-key")
    if settings.get("key"):
        return None if settings["key"] == NO_KEY else settings["key"]
    return default if Path(default).exists() else None


def state_dir(cli: str | None, settings: dict[str, Any]) -> str | None:
    return cli or os.environ.get("STATE_DIRECTORY") or settings.get("state_dir")


def notifier() -> tuple[Callable[[str], None] | None, float]:
    """systemd's notify function (sdnotify) and the watchdog ping interval (s): half of
    WatchdogSec, or 0.5 s. None when not started by systemd (no $NOTIFY_SOCKET)."""
    if not os.environ.get("NOTIFY_SOCKET"):
        return None, 0.5
    import sdnotify

    n = sdnotify.SystemdNotifier()
    usec = os.environ.get("WATCHDOG_USEC")
    interval = int(usec) / 2e6 if usec and usec.isdigit() else 0.5
    return n.notify, interval
