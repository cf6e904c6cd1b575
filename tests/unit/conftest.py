"""The unit tier's rule, enforced: a unit test touches no socket, starts no thread and no
subprocess (those are the integration tier's: tests/integration). Each test runs with
``socket.socket``, ``threading.Thread.start`` and ``subprocess.Popen`` replaced by a call
that fails the test and names what it tried."""

from __future__ import annotations

import socket
import subprocess
import threading

import pytest


class TierError(AssertionError):
    """A unit test reached for a socket, a thread or a subprocess."""


def _refuse(what: str):
    def refuse(*args, **kwargs):
        raise TierError(f"a unit test may not {what} (move it to tests/integration)")
    return refuse


@pytest.fixture(autouse=True)
def _no_sockets_threads_or_processes(monkeypatch):
    # tqdm's progress bars start a monitor thread unless told not to
    monkeypatch.setattr("tqdm.tqdm.monitor_interval", 0)
    monkeypatch.setattr(socket, "socket", _refuse("open a socket"))
    monkeypatch.setattr(threading.Thread, "start", _refuse("start a thread"))
    monkeypatch.setattr(subprocess, "Popen", _refuse("start a subprocess"))
