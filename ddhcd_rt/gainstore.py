"""The persisted gain sets of a controller: ``active.json`` (what it runs, and comes back
with after a restart), ``previous.json`` (what ``gains rollback`` returns to) and
``journal.jsonl`` (one line per activation: when, which id, from where).

Every replacement is atomic: the new file is written and fsynced beside the old one, then
renamed over it (``os.replace``), then the directory is fsynced. A kill at any point
leaves ``active.json`` either the old set or the new one, never a torn file; a leftover
temporary file is ignored and overwritten by the next write. The state directory is the
only place the service may write (``/var/lib/ddhcd``, systemd ``StateDirectory=``).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from .gains import GainError, GainSet, validate

ACTIVE, PREVIOUS, JOURNAL = "active.json", "previous.json", "journal.jsonl"


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(d: Path) -> None:
    fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _dumps(doc: dict[str, Any]) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()


class GainStore:
    """The gain sets under one state directory (created if missing, mode 0750)."""

    def __init__(self, state_dir: str | Path) -> None:
        self.dir = Path(state_dir)
        self.dir.mkdir(parents=True, exist_ok=True, mode=0o750)

    @property
    def active_path(self) -> Path:
        return self.dir / ACTIVE

    def _load(self, name: str, fingerprint: str, ts: float) -> GainSet | None:
        path = self.dir / name
        if not path.exists():
            return None
        try:
            return validate(json.loads(path.read_bytes()), fingerprint, ts)
        except (OSError, ValueError) as exc:  # GainError and JSONDecodeError are ValueErrors
            raise GainError(f"{path}: {exc}") from None

    def load_active(self, fingerprint: str, ts: float, log=print) -> GainSet | None:
        """The persisted active set, or the previous one if the active file is unusable
        (said in the log), or None when neither exists."""
        try:
            return self._load(ACTIVE, fingerprint, ts)
        except GainError as exc:
            log(f"ddhcd: persisted active gains unusable ({exc}); trying the previous set")
        try:
            return self._load(PREVIOUS, fingerprint, ts)
        except GainError as exc:
            log(f"ddhcd: persisted previous gains unusable too ({exc})")
            return None

    def previous_bytes(self) -> bytes | None:
        """The previous set's file as it is (the caller validates it)."""
        try:
            return (self.dir / PREVIOUS).read_bytes()
        except FileNotFoundError:
            return None

    def commit(self, doc: dict[str, Any], source: str, current: dict[str, Any] | None = None
               ) -> None:
        """Make ``doc`` the persisted active set; the set it replaces (``current``, or
        what ``active.json`` holds) becomes the previous one."""
        data = _dumps(doc)
        if current is None and self.active_path.exists():
            old = self.active_path.read_bytes()
        else:
            old = _dumps(current) if current is not None else None
        if old is not None and old != data:
            _write_atomic(self.dir / PREVIOUS, old)
        _write_atomic(self.active_path, data)
        self.journal({"event": "activate", "id": doc.get("id"), "source": source})

    def journal(self, entry: dict[str, Any]) -> None:
        entry = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **entry}
        with open(self.dir / JOURNAL, "a") as fh:
            fh.write(json.dumps(entry, sort_keys=True) + "\n")

    def last_activation(self) -> dict[str, Any] | None:
        try:
            lines = (self.dir / JOURNAL).read_text().splitlines()
        except OSError:
            return None
        for line in reversed(lines):
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by a kill: the ones before it still count
            if e.get("event") == "activate":
                return e
        return None
