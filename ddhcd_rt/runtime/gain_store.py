"""The persisted gain sets of a controller: ``active.json`` (what it runs, and comes back
with after a restart), ``previous.json`` (what ``gains rollback`` returns to) and
``journal.jsonl`` (one line per activation: when, which id, from where).

Every replacement is atomic: the new file is written and fsynced beside the old one under
a fresh name (``mkstemp``: O_EXCL, mode 0600), renamed over it (``os.replace``), then the
directory is fsynced. A kill at any point leaves ``active.json`` either the old set or the
new one, never a torn file; a leftover temporary file is never read. No file is opened
through a symbolic link (O_NOFOLLOW), and a state directory that anyone but its owner can
write is refused: a link planted there cannot make the service overwrite another file.
The state directory is the only place the service may write (``/var/lib/ddhcd``, systemd
``StateDirectory=``).
"""

from __future__ import annotations

import json
import logging
import os
import stat
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ddhcd_rt.control.gains import GainSet
from ddhcd_rt.core.errors import ConfigError, GainError

log = logging.getLogger(__name__)

ACTIVE, PREVIOUS, JOURNAL = "active.json", "previous.json", "journal.jsonl"
MAX_READ = 4 << 20  # bytes of a persisted set (gains.MAX_GAIN_FILE_BYTES)


def _fsync_dir(d: Path) -> None:
    fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _dumps(doc: dict[str, Any]) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()


class GainStore:
    """The gain sets under one state directory (created if missing, mode 0700).

    ``check`` (JSON bytes -> GainSet) is the controller's full check of a set, the same
    as for an upload (``gain_server.make_check``): a persisted set is trusted no more
    than a new one.
    """

    def __init__(self, state_dir: str | Path) -> None:
        self.dir = Path(state_dir)
        try:
            self.dir.mkdir(parents=True, exist_ok=True, mode=0o700)
            st = os.lstat(self.dir)
        except OSError as exc:
            raise ConfigError(f"state directory {str(self.dir)!r}: {exc.strerror}") from None
        if not stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"state directory {str(self.dir)!r}: not a directory (a "
                              "symbolic link is refused too)")
        if st.st_mode & 0o022:
            raise ConfigError(f"state directory {str(self.dir)!r}: writable by group or "
                              f"others (mode {stat.S_IMODE(st.st_mode):04o}); chmod go-w it")
        if st.st_uid not in (os.geteuid(), 0):
            raise ConfigError(f"state directory {str(self.dir)!r}: owned by uid {st.st_uid}, "
                              "not by this service's user")
        self.journal_errors: list[str] = []   # journal lines that could not be written

    @property
    def active_path(self) -> Path:
        return self.dir / ACTIVE

    # -- files -----------------------------------------------------------------------------
    def _read(self, name: str) -> bytes | None:
        """A file of the store as bytes (None if missing); never through a link."""
        try:
            fd = os.open(self.dir / name, os.O_RDONLY | os.O_NOFOLLOW)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise GainError(f"{self.dir / name}: cannot read: {exc.strerror} (a symbolic "
                            "link is refused)") from None
        with os.fdopen(fd, "rb") as fh:
            return fh.read(MAX_READ + 1)

    def _write_atomic(self, name: str, data: bytes) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.dir, prefix=f".{name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:   # mkstemp: O_EXCL, mode 0600
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.dir / name)  # replaces a link itself, never its target
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        _fsync_dir(self.dir)

    # -- the sets --------------------------------------------------------------------------
    def load_active(self, check: Callable[[bytes], GainSet]) -> GainSet | None:
        """The persisted active set, or the previous one if the active file is unusable
        (said in the log with the reason), or None when neither can be used."""
        for name, then in ((ACTIVE, "trying the previous set"),
                           (PREVIOUS, "starting with the configured gain file")):
            try:
                raw = self._read(name)
                if raw is None:
                    continue
                if len(raw) > MAX_READ:
                    raise GainError("larger than a gain set can be")
                return check(raw)
            except GainError as exc:
                log.warning("persisted gain set %s unusable (%s); %s", name, exc, then)
        return None

    def previous_id(self) -> str | None:
        """The id the previous set's file names (not validated: for ``gains show``)."""
        try:
            doc = json.loads(self._read(PREVIOUS) or b"null")
        except (GainError, ValueError, RecursionError):
            return None
        return doc.get("id") if isinstance(doc, dict) and isinstance(doc.get("id"), str) \
            else None

    def previous_bytes(self) -> bytes | None:
        """The previous set's file as it is (the caller validates it)."""
        return self._read(PREVIOUS)

    def commit(self, doc: dict[str, Any], source: str, current: dict[str, Any] | None = None
               ) -> None:
        """Make ``doc`` the persisted active set; the set it replaces (``current``, or
        what ``active.json`` holds) becomes the previous one."""
        data = _dumps(doc)
        old = _dumps(current) if current is not None else self._read(ACTIVE)
        if old is not None and old != data:
            self._write_atomic(PREVIOUS, old)
        self._write_atomic(ACTIVE, data)
        try:
            self.journal({"event": "activate", "id": doc.get("id"), "source": source})
        except OSError as exc:  # the record, not the set: the activation stands
            self.journal_errors.append(f"{self.dir / JOURNAL}: {exc.strerror}")

    def journal(self, entry: dict[str, Any]) -> None:
        entry = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **entry}
        fd = os.open(self.dir / JOURNAL,
                     os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o600)
        with os.fdopen(fd, "a") as fh:
            fh.write(json.dumps(entry, sort_keys=True) + "\n")

    def last_activation(self) -> dict[str, Any] | None:
        try:
            raw = self._read(JOURNAL)
        except GainError:
            return None
        for line in reversed((raw or b"").decode("utf-8", "replace").splitlines()):
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by a kill: the ones before it still count
            if isinstance(e, dict) and e.get("event") == "activate":
                return e
        return None

