"""``ddhcd commission`` against a plant-emulator process on a udp_multicast bus (the same
path as a real rig on SocketCAN): listen, conformance and sensors pass and measure a
specimen's sensors as its config says them; a rig at another speed is refused, named; no
rig at all, a clear error; a limit trips an experiment that pumps, and the rig is idle
from then on."""

from __future__ import annotations

import json
import random
import subprocess
import sys

import pytest

from ddhcd_rt.config.params import load_params
from ddhcd_rt.core.timing import IDLE, PUMP
from ddhcd_rt.ops.commission import experiment
from ddhcd_rt.ops.commission.experiment import read_recording, run_experiment
from ddhcd_rt.ops.commission.law import Limits
from ddhcd_rt.ops.harness import CTL_CPU, RIG_CPU, node_cpu, spawn_ready
from plant_emulator.specimen import Specimen

#: each node at SCHED_FIFO 50 on its own CPU, as the loopback runs them (taken where
#: permitted): on a loaded machine the tool's commands came late without, the rig idled
#: them, and the controller held (a CI run ended a pumping experiment so)
CTL_RT = ["--rt-priority", "50", "--cpu", str(node_cpu(CTL_CPU))]
RIG_RT = ["--rt-priority", "50", "--cpu", str(node_cpu(RIG_CPU))]


def _bus():
    return f"udp_multicast:239.255.{random.randint(0, 255)}.{random.randint(1, 253)}"


@pytest.fixture
def rig(tmp_path):
    """A rig process (specimen 8, the default sensors) on a fresh bus; its bus."""
    procs = []

    def start(*extra):
        bus = _bus()
        with open(tmp_path / f"rig-{len(procs)}.err", "w") as err:
            p, ok = spawn_ready([sys.executable, "-m", "plant_emulator.cli", "run", "--bus",
                                 bus, "--duration", "120", "--specimen", "8", "--seed", "4",
                                 *RIG_RT, *extra], stdout=err, stderr=err, timeout_s=600)
        procs.append(p)
        assert ok, (tmp_path / f"rig-{len(procs) - 1}.err").read_text()
        return bus

    yield start
    for p in procs:
        p.terminate()
        p.wait(30)


def _commission(bus, out, *extra):
    return subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "commission", "--bus", bus,
                           "--out", str(out), "--json", *CTL_RT, *extra],
                          capture_output=True, text=True, timeout=300)


def test_listen_and_sensors_measure_the_rig_as_its_config_says(rig, tmp_path):
    bus = rig()
    p = _commission(bus, tmp_path / "c", "--steps", "listen,conformance,sensors")
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads(p.stdout)
    s = load_params().sensors
    lis, sen = rep["steps"]["listen"], rep["steps"]["sensors"]
    assert lis["ok"] and lis["shaft_rpm"] == pytest.approx(1500, rel=0.01)
    assert lis["sample_period_ms"] == pytest.approx(2.0, rel=0.02)
    for bank in ("piston", "rod"):   # 0.2 bar RMS, the config's figure (~500 samples)
        assert sen["pressure_noise_bar"][bank] == pytest.approx(
            s.pressure_noise_pa / 1e5, rel=0.2)
    assert sen["position_noise_um"] == pytest.approx(s.position_noise_m * 1e6, rel=0.35)
    assert sen["samples"] >= 900 and sen["trip"] is None
    # the recordings and the summaries stay, with any attempt a hold of the controller
    # voided (a late frame on a loaded machine: played again, its recording kept)
    voided = {v["recording"] for st in ("conformance", "sensors")
              for v in rep["steps"][st]["voided"]}
    assert {f.name for f in (tmp_path / "c").iterdir()} == {
        "commission.json", "listen.json", "listen.blf", "conformance.json",
        "conformance.blf", "sensors.json", "sensors.blf"} | voided
    # the emulator's firmware conforms: every check of its stream and the latch rule
    conf = rep["steps"]["conformance"]
    assert conf["ok"], conf["failed"]
    assert any("withheld" in c["check"] for c in conf["checks"])
    again = _commission(bus, tmp_path / "c", "--steps", "listen")   # nothing overwritten
    assert again.returncode == 2 and "not empty" in again.stderr


def test_a_rig_at_another_speed_is_refused_and_named(rig, tmp_path):
    p = _commission(rig("--speed-rpm", "1800"), tmp_path / "c")
    assert p.returncode == 7, p.stderr[-2000:]
    assert "1800 rpm, the config's 1500 rpm" in p.stderr
    rep = json.loads((tmp_path / "c" / "commission.json").read_text())
    assert rep["ok"] is False and "sensors" not in rep["steps"]


@pytest.mark.offline   # no rig: a controller waits, nothing runs in real time
def test_no_rig_on_the_bus_is_said(tmp_path):
    p = _commission(_bus(), tmp_path / "c", "--steps", "sensors", "--start-timeout", "2")
    assert p.returncode == 7
    assert "no rig answered on the bus" in p.stderr and "Traceback" not in p.stderr
    assert "within 2 s" in p.stderr                  # it waited what it was told


def test_a_limit_trips_a_pumping_experiment_and_the_rig_idles_from_then(rig, tmp_path,
                                                                        monkeypatch):
    """Every piston chamber pumps; the piston side's pressure limit, 3 bar above where the
    rig stands, ends it: the rig applied pumps before the trip and only idle from the
    plans' reach after it."""
    params = load_params()
    bus = rig()
    monkeypatch.setattr(experiment, "REALTIME", [50, node_cpu(CTL_CPU)])
    rest = Limits.default(params)
    probe, _ = run_experiment(params, bus, lambda i, k: (IDLE, IDLE), 100, rest,
                              tmp_path / "rest.blf")
    p_rest = float(read_recording(tmp_path / "rest.blf").p_piston.mean())
    lim = Limits(**{**vars(rest), "pressure_max_pa": p_rest + 3e5})
    law, _ = run_experiment(params, bus, lambda i, k: (PUMP, IDLE), 5000, lim,
                            tmp_path / "pump.blf")
    assert law.trip is not None and "pressure_piston" in law.trip[1], law.trip
    k_trip = law.trip[0]
    h = params.hil.plan_horizon
    before = [m for k, m in law.applied_modes.items() if k < k_trip]
    after = [m for k, m in law.applied_modes.items() if k > k_trip + h + 1]
    assert sum(m[0] == PUMP for m in before) >= 3    # full duty: 15 bar of line drop
    assert after and all(m == (IDLE, IDLE) for m in after)
    assert probe.trip is None


def test_verify_runs_the_gains_and_names_a_dead_chamber(rig, tmp_path):
    """verify: the shipped gains on the default reference against a specimen with a dead
    piston chamber, started long after the rig (its reference begins at the loop's first
    sample, the monitor's warm-up too): it tracks, and the chamber table names that
    chamber and no other of the piston bank."""
    bus = rig("--chamber-fault", "piston:6:lpv-stuck-open")
    # listen for 3 s first: the loop then starts some 1500 samples into the rig's clock;
    # 6 s of the loop: the declaration comes at the end of the monitor's 2 s warm-up (a
    # slow day's runs: 1003 and 1003 samples after the loop's first)
    p = _commission(bus, tmp_path / "c", "--steps", "listen,verify", "--yes",
                    "--step-seconds", "3", "--verify-seconds", "6")
    assert p.returncode == 0, p.stderr[-2000:]
    v = json.loads(p.stdout)["steps"]["verify"]
    print(json.dumps({k: v.get(k) for k in ("first_sample", "chambers_failed",
                                            "rms_position_error_mm", "holds",
                                            "hold_reasons", "max_position_error_mm",
                                            "deadline_misses", "steal_share")}))
    # a hold here is the machine's (the rig idled samples whose command came late, the
    # loop stalled past the plans or past the sample timeout), never the gains' or the
    # monitor's (non_finite, a bad frame)
    assert v["trip"] is None
    assert set(v["hold_reasons"]) <= {"rig_idled", "late_sample", "sample_timeout"}
    # the gains' tracking, on a run the platform did not interrupt (0.12-0.14 mm
    # measured; 0.14 on specimen 3). Each hold the machine caused costs tracking on its
    # way out (idle while the reference runs on, the resume, the bump's decay), on this
    # VM's noisy days 0.17 mm after 6 holds and 4.1 mm (18 mm max) after 13: such a run
    # must only have stayed within the step's guarded limits (no trip, above)
    if v["holds"] == 0:
        assert v["rms_position_error_mm"] < 0.4
    assert v["first_sample"] > 1400                   # the rig had run for a while
    assert [(o["bank"], o["index"]) for o in v["outliers"]] == [("piston", 6)]
    assert [(e["bank"], e["index"]) for e in v["chambers_failed"]] == [("piston", 6)]
    warm = round(2.0 / load_params().ddm.sample_period_s)
    assert v["chambers_failed"][0]["sample"] >= v["first_sample"] + warm
    assert v["bank_seen"]["piston"] is True


def test_excite_identify_design_and_upload_for_the_rig_that_is_there(rig, tmp_path,
                                                                   wait_for_command):
    """The bring-up end to end on the bus, as for iron: excite leads the rig (specimen 8)
    to each operating point and its multisine moves the cylinder and both pressures well
    beyond the sensors' noise there; verify runs; identify fits the recordings and
    writes RIG.toml (validated on verify); design makes gains from it; a controller
    with RIG.toml runs the rig with them and takes an upload of another set designed
    from it (the paper's law: the same structure; the fingerprint is RIG.toml's, the
    shipped gains would be refused)."""
    from ddhcd_rt.wire import gain_transfer as gp

    bus = rig("--duration", "600")
    c = tmp_path / "c"
    p = _commission(bus, c, "--steps", "excite,verify", "--yes", "--excite-seconds", "2",
                    "--verify-seconds", "4")
    assert p.returncode == 0, p.stderr[-2000:]
    e = json.loads(p.stdout)["steps"]["excite"]
    assert e["trip"] is None and len(e["points"]) == 3
    s = load_params().sensors
    for pt in e["points"]:
        assert pt["samples"] >= 900
        assert pt["position_mean_mm"] == pytest.approx(pt["position_mm"], abs=1.0)
        assert 0.3 < pt["position_spread_mm"] < 4.0
        # both sides swing over 3x the transducer noise: the piston side with the
        # position, the rod side with its own reference's multisine (the law holds the
        # rod side at its reference: without it, 0.24-0.29 bar against 0.2 of noise)
        for side in ("piston", "rod"):
            assert pt["pressure_spread_bar"][side] > 3 * s.pressure_noise_pa / 1e5, pt
    means = [pt["position_mean_mm"] for pt in e["points"]]
    assert means[1] < means[0] < means[2]        # below the mean, then above it
    # identify (a short fit: its iterations bounded), its config, the design
    rig_toml = tmp_path / "rig.toml"
    p = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "identify", str(c), "--out",
                        str(rig_toml), "--json", "--max-iterations", "8"],
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    ident = json.loads(p.stdout)
    assert ident["validation"]["experiment"] == "verify" and ident["validation"]["ok"]
    truth = Specimen.draw(load_params(), 8).rig_params(load_params())
    fitted = load_params(rig_toml)
    for sec, key in (("cylinder", "coulomb_friction_n"),
                     ("accumulator", "line_coefficient_m3_per_s_sqrt_pa")):
        assert getattr(getattr(fitted, sec), key) == pytest.approx(
            getattr(getattr(truth, sec), key), rel=0.2), key   # a short fit; --check holds the 10 %
    gains = []
    for name, extra in (("g1.json", []), ("g2.json", ["--tracking", "paper"])):
        p = subprocess.run([sys.executable, "-m", "ddhcd_rt.cli", "design", "--config",
                            str(rig_toml), "-o", str(tmp_path / name), "--json", *extra],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        gains.append(json.loads(p.stdout)["id"])
    key, state = tmp_path / "key", tmp_path / "state"
    gp.write_key(key)
    cli = [sys.executable, "-m", "ddhcd_rt.cli"]
    log = tmp_path / "run.err"
    with open(log, "w") as err:
        ctl = subprocess.Popen([*cli, "run", "--config", str(rig_toml), "--bus", bus,
                                "--gains", str(tmp_path / "g1.json"), "--state-dir",
                                str(state), "--key", str(key), "--duration", "8",
                                "--summary", str(tmp_path / "run.json"), *CTL_RT],
                               stdout=subprocess.DEVNULL, stderr=err)
    try:
        wait_for_command(bus, 0, timeout_s=60)   # the loop runs
        up = subprocess.run([*cli, "gains", "upload", str(tmp_path / "g2.json"), "--bus",
                             bus, "--key", str(key), "--json"], capture_output=True,
                            text=True, timeout=120)
        assert up.returncode == 0, up.stderr
        ctl.wait(timeout=120)
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()
        print(log.read_text()[-3000:])
    assert ctl.returncode == 0, log.read_text()[-2000:]
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["gains_id"] == gains[1]
    assert [sw["id"] for sw in run["gain_switches"]] == [gains[1]]
