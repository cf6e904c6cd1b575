"""The real-time processes import what the loop needs, nothing of the design tools; the
shipped gain file fits the default parameters."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from ddhcd_rt.gains import load
from ddhcd_rt.loopback import default_gains_path


def test_realtime_processes_do_not_import_design_tools():
    code = (
        "import sys\n"
        "from ddhcd_rt import cli\n"
        "cli.build_parser()\n"
        "import ddhcd_rt.node, ddhcd_rt.controller, ddhcd_rt.protocol, ddhcd_rt.bus\n"
        "import plant_emulator.cli, plant_emulator.rig\n"
        "plant_emulator.cli.build_parser()\n"
        "bad = [m for m in ('control', 'matplotlib', 'ddhcd_rt.design.lqr') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_shipped_gains_fit_the_defaults(params):
    from ddhcd_rt.design.lqr import design

    g = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
    fresh = design(params, "full")
    assert g.n_states == fresh["model"]["states"]
    assert np.allclose(g.K_s, np.array(fresh["gains"]["K_s"]), rtol=1e-6, atol=1e-9)
