"""The rig's sensors: what a measurement is made of besides the true signal.

Each pressure transducer (cylinder sides, accumulators) reads the true gauge pressure
through a first-order lag (its bandwidth), adds its zero offset and white noise; the
position sensor adds its offset and noise and reads in steps of its resolution; the shaft
encoder reads the angle in steps of one count. The figures are ``params.sensors``
(docs/model.md, "Sensors"); the noise is drawn from a seeded generator, so a run repeats.
``Sensors.ideal()`` passes the true signals on unchanged.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ddhcd_rt.config.params import Params
from plant_emulator.model import Measurement

_PRESSURES = ("pressure_piston_pa", "pressure_rod_pa", "pressure_acc_piston_pa",
              "pressure_acc_rod_pa")
_OFFSETS = ("pressure_offset_piston_pa", "pressure_offset_rod_pa",
            "pressure_offset_acc_piston_pa", "pressure_offset_acc_rod_pa")


class Sensors:
    """``read(measurement) -> measurement`` once per sample, in sample order.

    ``params``: the rig's (a specimen's offsets included); ``seed``: the noise's;
    ``ideal``: no sensor model at all (the design model's perfect sensors).
    """

    def __init__(self, params: Params, seed: int = 0, ideal: bool = False) -> None:
        s = params.sensors
        self.ideal = ideal
        self.figures = s
        self._rng = np.random.default_rng(seed)
        ts = params.ddm.sample_period_s
        # the lag's exact discretisation over one sample (the input held over the sample)
        self._a = 1.0 - math.exp(-2.0 * math.pi * s.pressure_bandwidth_hz * ts)
        self._lag: list[float] | None = None
        self._offsets = [float(getattr(s, k)) for k in _OFFSETS]
        self._count_rad = 2.0 * math.pi / s.encoder_counts_per_rev

    @classmethod
    def none(cls, params: Params) -> Sensors:
        """The ideal sensors: every reading is the true signal."""
        return cls(params, ideal=True)

    def read(self, m: Measurement) -> Measurement:
        """The sensors' reading of the true signals ``m`` at its sample."""
        if self.ideal:
            return m
        s = self.figures
        true = [getattr(m, k) for k in _PRESSURES]
        if self._lag is None:
            self._lag = list(true)   # at rest since before the first sample
        else:
            a = self._a
            self._lag = [y + a * (x - y) for y, x in zip(self._lag, true, strict=True)]
        noise = self._rng.standard_normal(5)
        p = [y + o + s.pressure_noise_pa * float(n)
             for y, o, n in zip(self._lag, self._offsets, noise[:4], strict=True)]
        x = m.position_m + s.position_offset_m + s.position_noise_m * float(noise[4])
        if s.position_resolution_m > 0:
            x = round(x / s.position_resolution_m) * s.position_resolution_m
        q = self._count_rad
        angle = math.floor(m.shaft_angle_rad / q) * q
        return dataclasses.replace(m, shaft_angle_rad=angle, position_m=x,
                                   **dict(zip(_PRESSURES, p, strict=True)))
