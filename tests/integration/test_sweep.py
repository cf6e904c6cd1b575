"""``ddhcd robustness`` and ``ddhcd sweep``: the servo gains against plants that are
not their design model, and a grid of designs x plants on a dask.distributed cluster that
the test starts (its client is a concurrent.futures executor)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.offline  # runs no node in real time

pytest.importorskip("control")


def test_every_row_of_the_robustness_table_is_stable_within_1_mm():
    from ddhcd_rt.ops.robustness import CASES, robustness

    res = robustness(duration_s=10.0, workers=2)
    rows = {r["case"]: r for r in res["rows"]}
    assert set(rows) == {name for name, _ in CASES}
    for name, r in rows.items():
        assert r["stable"], name
        assert r["rms_position_error_m"] <= 1e-3, (name, r["rms_position_error_m"])
    assert res["ok"] and res["all_stable"]
    # the plants really differ: the nominal row is not every row
    assert len({round(r["rms_position_error_m"], 7) for r in rows.values()}) > 5
    # each speed has its design (its own sample period), the rest run the nominal one
    assert rows["shaft 1200 rpm (its own design)"]["reference_time_scale"] < 1.0  # shaped
    assert rows["nominal"]["reference_time_scale"] == 1.0


def test_a_sweep_runs_on_a_dask_cluster_and_writes_its_table_and_plot(tmp_path):
    distributed = pytest.importorskip("distributed")
    pytest.importorskip("matplotlib")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
        out = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "sweep", "--scheduler",
                              cluster.scheduler_address, "--q", "5,50", "--volume-l", "1.5,3",
                              "--precharge", "0.8,1", "--duration", "3", "--out",
                              str(tmp_path), "--json"], capture_output=True, text=True,
                             timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout)
    assert res["points"] == 8 and res["stable"] == 8
    grid = {(r["q_integral_position"], r["accumulator_volume_l"], r["precharge_factor"])
            for r in res["rows"]}
    assert grid == {(q, v, p) for q in (5.0, 50.0) for v in (1.5, 3.0) for p in (0.8, 1.0)}
    # every point ran on the cluster's workers, not in the CLI's process
    assert {r["worker_pid"] for r in res["rows"]} <= worker_pids
    # each plant is its own: the accumulator volume changes the run
    by_vol = {v: [r["shaft_energy_j"] for r in res["rows"] if r["accumulator_volume_l"] == v]
              for v in (1.5, 3.0)}
    assert by_vol[1.5] != by_vol[3.0]
    assert res["best"]["rms_position_error_m"] == min(r["rms_position_error_m"]
                                                      for r in res["rows"])
    assert (tmp_path / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    lines = (tmp_path / "sweep.csv").read_text().splitlines()
    assert len(lines) == 9 and "rms_position_error_m" in lines[0]


def test_a_sweep_runs_on_a_tls_cluster_with_its_files(tmp_path):
    """``--scheduler tls://...`` with the cluster's CA and this client's certificate and
    key: the points run there, encrypted (a self-signed certificate made by openssl
    serves as CA and for every side)."""
    distributed = pytest.importorskip("distributed")
    from distributed.security import Security

    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout",
                    str(key), "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "basicConstraints=critical,CA:TRUE"],
                   check=True, capture_output=True, timeout=120)
    c, k = str(cert), str(key)
    sec = Security(tls_ca_file=c, tls_scheduler_cert=c, tls_scheduler_key=k,
                   tls_worker_cert=c, tls_worker_key=k, tls_client_cert=c, tls_client_key=k,
                   require_encryption=True)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  protocol="tls://", security=sec,
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tls://")
        out = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "sweep", "--scheduler",
                              cluster.scheduler_address, "--tls-ca", c, "--tls-cert", c,
                              "--tls-key", k, "--q", "5", "--volume-l", "1.5",
                              "--precharge", "1", "--duration", "0.5", "--out",
                              str(tmp_path / "out"), "--json"], capture_output=True,
                             text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout)
    assert res["points"] == 1 and res["rows"][0]["worker_pid"] != os.getpid()
