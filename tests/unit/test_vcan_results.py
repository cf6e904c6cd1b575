"""The vcan tier's results come out of the guest as each test ends (issue 31): the
hook in ``tests/vcan/conftest.py`` writes one line per test to ``DDHCD_VCAN_RESULTS``,
a failure's or an error's text with it, so a guest that runs out of time still tells
which tests passed and which failed and why (``tests/vcan/run`` prints them)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

VCAN = Path(__file__).resolve().parents[1] / "vcan"


def test_each_result_is_written_as_the_test_ends(tmp_path):
    shutil.copy(VCAN / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_some.py").write_text(
        "import pytest\n"
        "@pytest.fixture\n"
        "def broken():\n    raise RuntimeError('setup went wrong')\n"
        "def test_good():\n    assert True\n"
        "def test_bad():\n    assert 1 + 1 == 3, 'arithmetic'\n"
        "def test_setup(broken):\n    pass\n"
        "@pytest.mark.skip(reason='not here')\n"
        "def test_skipped():\n    pass\n")
    results = tmp_path / "results"
    env = dict(os.environ, DDHCD_VCAN_RESULTS=str(results))
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        str(tmp_path)], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    assert p.returncode == 1, p.stdout + p.stderr
    text = results.read_text()
    heads = [ln.split(" (")[0] for ln in text.splitlines() if ln.startswith("vcan-test:")]
    assert heads == ["vcan-test: PASSED test_some.py::test_good",
                     "vcan-test: FAILED test_some.py::test_bad",
                     "vcan-test: ERROR test_some.py::test_setup",
                     "vcan-test: SKIPPED test_some.py::test_skipped"], text
    assert "arithmetic" in text and "setup went wrong" in text   # the failures' text
