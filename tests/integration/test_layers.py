"""The rooms and which may import which (pyproject's [tool.importlinter] contracts, the
README's "Layout"): checked with import-linter, as ``lint-imports`` does."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.offline  # runs no node in real time

ROOT = Path(__file__).resolve().parents[2]


def test_import_contracts_are_kept():
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert exe, "import-linter is a test extra: pip install -e '.[test]'"
    p = subprocess.run([exe, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "Contracts: 4 kept, 0 broken." in p.stdout


def _contracts_on_a_copy(tmp_path, module, line):
    """lint-imports on a copy of the packages where ``module`` (a path under the root)
    has ``line`` added."""
    import shutil as sh

    for d in ("ddhcd_rt", "plant_emulator"):
        sh.copytree(ROOT / d, tmp_path / d, ignore=sh.ignore_patterns("__pycache__"))
    sh.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    with open(tmp_path / module, "a") as fh:
        fh.write(f"\n{line}  # noqa\n")
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    return subprocess.run([exe, "--no-cache"], cwd=tmp_path, capture_output=True, text=True,
                          env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})


def test_a_broken_contract_is_found(tmp_path):
    """The check bites: the same contracts on a copy where the runtime imports the
    emulator fail."""
    p = _contracts_on_a_copy(tmp_path, "ddhcd_rt/runtime/systemd.py",
                             "import plant_emulator.model")
    assert p.returncode != 0 and "BROKEN" in p.stdout, p.stdout + p.stderr


def test_an_import_circle_is_found(tmp_path):
    """The gain schema importing the model (which imports the schema) is a circle the
    acyclic contract names, even inside a function (a lazy import)."""
    p = _contracts_on_a_copy(tmp_path, "ddhcd_rt/control/gains.py",
                             "def _f():\n    import ddhcd_rt.control.model")
    assert p.returncode != 0 and "no import circle" in p.stdout, p.stdout
    assert "BROKEN" in p.stdout and ".model -> .gains" in p.stdout, p.stdout
