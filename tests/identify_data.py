"""What the identification's tests share, in both tiers: an experiment made offline (the
product's law in lock-step with the emulator's plant, the rig's one-sample timing and its
echo, as ``ddhcd commission``'s excite step plays it), and such an experiment written as
a commissioning's recording (the rig's frames, DBC-encoded, in a .blf) with its
summaries, so that ``ddhcd identify`` reads it as it reads a rig's."""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.gains import default_gains_path, load
from ddhcd_rt.control.law import Controller, Sample
from ddhcd_rt.control.references import delayed
from ddhcd_rt.ops.commission.closed_loop import rod_following
from ddhcd_rt.ops.commission.excitation import excitation
from ddhcd_rt.ops.identify.experiments import Experiment
from ddhcd_rt.wire import protocol as proto
from plant_emulator.model import Plant
from plant_emulator.sensors import Sensors

ACC_EVERY = 5   # the ACCUMULATOR frame's cycle (samples)


def offline_excite(params: Params, rig: Params, seconds: float = 2.0, seed: int = 1,
                   sensors: bool = True, step_s: float | None = None,
                   k0: int = 40) -> Experiment:
    """The excite step's experiment played offline against a plant with the parameters
    ``rig`` (the design chambers), the shipped gains believing ``params``: a multisine
    of ``seconds`` at each operating point. ``k0``: the sample it begins at (the rig's
    clock has run since before); ``sensors``: the default sensor model (noise seeded by
    ``seed``), else the true signals."""
    gains = load(default_gains_path(), params.fingerprint(), params.ddm.sample_period_s)
    ex = excitation(params, seconds)
    ref = delayed(ex, (k0 + 1) * params.ddm.sample_period_s)
    ctl = Controller(gains, params.ddm.chambers_per_bank, ref,
                     params.control.rod_pressure_reference_pa, params.ddm.sample_period_s,
                     rod_reference=rod_following(ex, ref))
    plant = Plant(rig, step_s=step_s)
    sens = Sensors(rig, seed, ideal=not sensors)
    plant.advance_samples(k0)   # at rest until the experiment's first sample
    n = round((ex.span_s + 0.5) / params.ddm.sample_period_s)
    x, pp, pr, acc, modes = [], [], [], [], []
    nxt = (0, 0)
    for j in range(n):
        k = k0 + j
        m = sens.read(plant.measure())
        x.append(m.position_m)
        pp.append(m.pressure_piston_pa)
        pr.append(m.pressure_rod_pa)
        if k % ACC_EVERY == 0:
            acc.append((j, m.pressure_acc_piston_pa, m.pressure_acc_rod_pa))
        if j == 0:
            ctl.reset(Sample(k, m.pressure_piston_pa, m.pressure_rod_pa, m.position_m))
        applied = nxt   # what the command for k (decided at k - 1) said
        plant.apply_sample_decisions(k, *applied)
        modes.append(applied)
        d = ctl.step(Sample(k, m.pressure_piston_pa, m.pressure_rod_pa, m.position_m))
        nxt = (d.mode_piston, d.mode_rod)
        plant.advance_samples(1)
    return Experiment("excite", k0, np.array(x), np.array(pp), np.array(pr),
                      np.array(modes[:-1], dtype=np.int8), np.array(acc, dtype=float),
                      rig.ddm.speed_rpm)


def write_recording(path: Path, ex: Experiment, speed_rpm: float | None = None) -> None:
    """``ex`` as the rig's frames of each sample (SHAFT, PRESSURE, POSITION with the
    echo of the sample before, ACCUMULATOR where it has a reading) in a .blf, each
    message its E2E counter; ``speed_rpm``: the shaft speed the frames say (default the
    experiment's)."""
    codec = proto.Codec()
    rpm = ex.shaft_rpm if speed_rpm is None else speed_rpm
    acc = {int(j): (a, b) for j, a, b in ex.acc}
    alive = proto.AliveCounters()   # each message's E2E counter, as the rig's

    writer = can.Logger(str(path))
    try:
        for j in range(ex.n):
            k = ex.k0 + j
            t = k * 2e-3
            applied = ((int(ex.modes[j - 1, 0]), int(ex.modes[j - 1, 1]), "fresh", 0)
                       if j > 0 else (0, 0, "none", 0))
            frames = [codec.shaft(k, 0.0, rpm * np.pi / 30.0, alive.next(proto.SHAFT)),
                      codec.pressure(k, ex.p_piston[j], ex.p_rod[j], alive.next(proto.PRESSURE)),
                      codec.position(k, ex.x[j], alive.next(proto.POSITION), applied)]
            if j in acc:
                frames.append(codec.accumulator(k, *acc[j], alive.next(proto.ACCUMULATOR)))
            for m in frames:
                m.timestamp = t
                writer.on_message_received(m)
    finally:
        writer.stop()


def write_commissioning(directory: Path, params: Params, ex: Experiment, *,
                        trip: str | None = None, speed_rpm: float | None = None,
                        fingerprint: str | None = None, verify: Experiment | None = None
                        ) -> Path:
    """A commissioning directory with ``ex`` as its excite step (and ``verify``): the
    recordings and the summaries ``ddhcd commission`` writes (``trip``: the step stopped
    at that limit; ``fingerprint``: the config it says it ran against)."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "commission.json").write_text(json.dumps(
        {"config_fingerprint": fingerprint or params.fingerprint(), "steps": {}, "ok": True}))
    for name, e in (("excite", ex), ("verify", verify)):
        if e is None:
            continue
        write_recording(directory / f"{name}.blf", e, speed_rpm)
        # the law ran from the experiment's second sample, for all but its last
        (directory / f"{name}.json").write_text(json.dumps(
            {"first_sample": e.k0 + 1, "samples": e.n - 2, "trip": trip}))
    return directory
