"""The emulator's own kernel driven by what the rig applied: an experiment's prediction
for a set of parameters.

The run starts at the recording's first sample with the drive at rest where the sensors
saw it (the accumulators at the cylinder sides' pressures: at rest no oil flows in their
lines) and applies each sample's echoed modes at that sample, as the rig did. Every
``window`` samples the mechanical state (position, velocity, both cylinder pressures) is
set to what the sensors saw there (a local quadratic fit over ``ANCHOR_HALF`` samples
each side: their noise averaged), while the accumulators' oil and the chambers go on
from the model's own: the prediction is then ``window`` samples ahead of the
measurements, not the whole experiment, so that a parameter's error shows as the
misfit it makes in that time and not as a drift that grows with the experiment (the
position integrates the flows; over 20 s a small volume error would dominate every
other). The accumulators carry on because they are not measured at every sample and
their oil, at a stiff line, decides the flows: set from a 0.2 bar reading, it would
push tens of cm^3 into the cylinder at once.

The kernel runs at ``FIT_STEP_S`` (twice the emulator's step): the prediction of the true
parameters misfits the specimen's recordings by 0.22 against 0.20 bar RMS (the
transducers' noise) at 0.6 of the time (docs/operations.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.physics import accumulator_pressure
from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP, motor_slot, pump_slot
from ddhcd_rt.ops.identify.experiments import Experiment
from plant_emulator import kernel as K
from plant_emulator.model import Plant, accumulator_oil_at

FIT_STEP_S = 4.0e-5      # the kernel's step in the fit (s)
WINDOW_SAMPLES = 500     # samples between two anchors (1 s at 2 ms)
ANCHOR_HALF = 10         # the anchor's fit: this many samples each side
REST_SAMPLES = 10        # the start at rest: the mean of the first samples


@dataclass
class Prediction:
    """What the model predicts at each sample of an experiment (rows 1..N-1: the state
    after the sample before was applied) and at each accumulator reading; ``scored``
    marks the rows the fit compares (from the first anchor on)."""

    x: np.ndarray
    p_piston: np.ndarray
    p_rod: np.ndarray
    acc: np.ndarray          # float[M, 2]
    scored: np.ndarray       # bool[N]


def _fit_at(v: np.ndarray, i: int, half: int = ANCHOR_HALF) -> tuple[float, float]:
    """A quadratic through ``v`` over ``i ± half``: its value and slope (per sample) at i."""
    lo, hi = max(0, i - half), min(v.size, i + half + 1)
    c = np.polyfit(np.arange(lo, hi) - i, v[lo:hi], 2)
    return float(c[2]), float(c[1])


class Anchors:
    """An experiment's anchors: the sample index of each and the mechanical state the
    sensors saw there (x, v, p_piston, p_rod); computed once, used by every replay."""

    def __init__(self, ex: Experiment, ts: float, n_chambers: int,
                 window: int = WINDOW_SAMPLES) -> None:
        # the first anchor a couple of revolutions in: the strokes latched before the
        # recording began (none are echoed) are over by then
        first = max(REST_SAMPLES, 2 * n_chambers)
        self.at: dict[int, tuple[float, float, float, float]] = {}
        for i in range(first, ex.n - 1, window):
            x, v = _fit_at(ex.x, i)
            pp, _ = _fit_at(ex.p_piston, i)
            pr, _ = _fit_at(ex.p_rod, i)
            self.at[i] = (x, v / ts, pp, pr)
        self.first = first
        r = slice(0, min(REST_SAMPLES, ex.n))
        self.rest = (float(ex.x[r].mean()), float(ex.p_piston[r].mean()),
                     float(ex.p_rod[r].mean()))


def replay(params: Params, ex: Experiment, anchors: Anchors,
           step_s: float = FIT_STEP_S) -> Prediction:
    """``ex`` replayed with ``params`` (a candidate's): the prediction at every sample."""
    pl = Plant(params, step_s=step_s)
    n = pl.n
    a, patm = params.accumulator, params.oil.atmospheric_pressure_pa
    x0, pp0, pr0 = anchors.rest
    # the plant's sample j is the experiment's k0 + j: the shaft's angle repeats every
    # revolution, so a plant started at k0 mod n samples in has the rig's angles
    pl.advance_samples(ex.k0 % n)
    pl.mech[:] = [x0, 0.0, pp0, pr0,
                  accumulator_oil_at(pp0, a.volume_piston_m3, a.precharge_piston_pa,
                                     a.gas_exponent, patm),
                  accumulator_oil_at(pr0, a.volume_rod_m3, a.precharge_rod_pa,
                                     a.gas_exponent, patm)]
    N = ex.n
    out = np.empty((N, 3))
    out[0] = x0, pp0, pr0
    acc_at = {int(j): i for i, j in enumerate(ex.acc[:, 0])}
    acc = np.full((ex.acc.shape[0], 2), np.nan)
    mech, modes, at = pl.mech, ex.modes, anchors.at
    for j in range(N - 1):
        if j in at:
            mech[K.X], mech[K.V], mech[K.PP], mech[K.PR] = at[j]
        k = ex.k0 + j
        for b in (0, 1):
            m = modes[j, b]
            if m == PUMP:
                pl.set_decision(b, pump_slot(k, n), PUMP)
            elif m == MOTOR:
                pl.set_decision(b, motor_slot(k, n), MOTOR)
            else:
                pl.set_decision(b, pump_slot(k, n), IDLE)
                pl.set_decision(b, motor_slot(k, n), IDLE)
        pl.advance_samples(1)
        out[j + 1] = mech[K.X], mech[K.PP], mech[K.PR]
        i = acc_at.get(j + 1)
        if i is not None:
            acc[i] = (accumulator_pressure(mech[K.VOP], a.volume_piston_m3,
                                           a.precharge_piston_pa, a.gas_exponent, patm),
                      accumulator_pressure(mech[K.VOR], a.volume_rod_m3,
                                           a.precharge_rod_pa, a.gas_exponent, patm))
    scored = np.zeros(N, dtype=bool)
    scored[anchors.first + 1:] = True
    return Prediction(out[:, 0], out[:, 1], out[:, 2], acc, scored)
