"""The real-time processes import what the loop needs and nothing of the design tools,
the emulator's physics or the fault runner (``ddhcd run`` once loaded plant_emulator
through the DLTI model); each probed in a process of its own."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid

import pytest

from ddhcd_rt.control.gains import default_gains_path

pytestmark = pytest.mark.offline  # runs no node in real time

# asammdf and pandas: python-can loads them at `import can` where installed; ddhcd_rt defers
# them to the processes that write or read MF4 (ddhcd_rt/__init__.py)
HEAVY = ("plant_emulator", "matplotlib", "control", "numba", "ddhcd_rt.design",
         "ddhcd_rt.ops", "ddhcd_rt.ops.faults", "foxglove", "asammdf", "pandas")

PROBE = r"""
import json, sys
from ddhcd_rt.cli import main
rc = main(json.loads(sys.argv[1]))
heavy = json.loads(sys.argv[2])
loaded = [m for m in heavy if sys.modules.get(m) is not None]  # None: deferred
with open(sys.argv[3], "w") as fh:
    json.dump({"rc": rc, "loaded": loaded}, fh)
"""



def _probe(tmp_path, argv):
    out = tmp_path / "probe.json"
    p = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argv), json.dumps(HEAVY),
                        str(out)], capture_output=True, text=True, timeout=120)
    assert out.exists(), p.stderr
    return json.loads(out.read_text()), p


def test_ddhcd_run_loads_no_emulator_no_design_tools_no_fault_runner(tmp_path):
    """The command path the systemd unit runs, start to summary."""
    got, p = _probe(tmp_path, ["run", "--bus", f"virtual:{uuid.uuid4().hex[:6]}",
                               "--gains", str(default_gains_path()), "--duration", "0.3",
                               "--summary", str(tmp_path / "s.json")])
    assert got["rc"] == 0, p.stderr
    assert got["loaded"] == [], got


def test_ddhcd_help_is_light(tmp_path):
    """The parser of every subcommand loads none of the heavy modules, nor numpy, scipy
    or the parameters (a subcommand imports what it needs when it runs)."""
    light = [*HEAVY, "numpy", "scipy", "ddhcd_rt.config.params", "ddhcd_rt.control"]
    code = ("import sys, json\nfrom ddhcd_rt.cli import build_parser\nbuild_parser()\n"
            f"print(json.dumps([m for m in {light!r} if sys.modules.get(m) is not None]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert json.loads(out.stdout) == []


def test_the_rig_loads_no_design_tools_and_no_controller(tmp_path):
    code = ("import sys, json\nfrom plant_emulator import cli, rig\ncli.build_parser()\n"
            "print(json.dumps([m for m in ('matplotlib', 'control', 'ddhcd_rt.design', "
            "'ddhcd_rt.runtime', 'ddhcd_rt.control', 'ddhcd_rt.ops') if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert json.loads(out.stdout) == []


def test_a_missing_design_extra_is_said_with_what_to_install(tmp_path):
    """python-control hidden (as on a runtime-only install): ``ddhcd design`` says what to
    install and exits 4; ``ddhcd run --help`` still works."""
    code = ("import sys; sys.modules['control'] = None\n"
            "from ddhcd_rt.cli import main\n"
            f"sys.exit(main(['design', '-o', {str(tmp_path / 'g.json')!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 4, p.stderr
    assert p.stderr.strip().splitlines()[-1] == \
        "ddhcd design: needs control: pip install 'ddhcd[design]'"
    ok = subprocess.run([sys.executable, "-c", code.replace(
        f"['design', '-o', {str(tmp_path / 'g.json')!r}]", "['run', '--help']")],
        capture_output=True, text=True)
    assert ok.returncode == 0 and "--bus" in ok.stdout
