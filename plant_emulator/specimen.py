"""A specimen: one rig's own parameters, which differ from the design model's the way a
real machine's do. The controller never reads them.

``Specimen.draw(params, seed)`` draws every parameter from its tolerance band
(:data:`BANDS`, :data:`CHAMBER_BANDS`: docs/model.md, "A specimen"); ``Specimen.load``
reads a TOML file with the same sections and keys as the config, plus ``[chambers]``
(each key a list of N_c values per bank: ``piston = [...]``, ``rod = [...]``).
``as_dict`` gives every parameter it sets, so that a result can be traced to it.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.config.params import ConfigError, Params, load_params
from plant_emulator.model import CHAMBER_KEYS, ChamberFault, Plant, design_chambers
from plant_emulator.sensors import Sensors

#: (section, key) -> (kind, low, high): "scale" multiplies the design value by a uniform
#: draw in [low, high]; "uniform" draws the value itself; "offset" adds a uniform draw
BANDS: dict[tuple[str, str], tuple[str, float, float]] = {
    ("cylinder", "coulomb_friction_n"): ("scale", 0.7, 1.3),
    ("cylinder", "stribeck_friction_n"): ("scale", 0.7, 1.3),
    ("cylinder", "viscous_friction_ns_per_m"): ("scale", 0.7, 1.3),
    ("cylinder", "stribeck_velocity_m_per_s"): ("scale", 0.7, 1.3),
    ("cylinder", "bulk_modulus_max_pa"): ("scale", 0.8, 1.2),
    ("oil", "air_fraction"): ("uniform", 0.005, 0.02),
    ("accumulator", "precharge_piston_pa"): ("scale", 0.9, 1.1),
    ("accumulator", "precharge_rod_pa"): ("scale", 0.9, 1.1),
    ("accumulator", "volume_piston_m3"): ("scale", 0.95, 1.05),
    ("accumulator", "volume_rod_m3"): ("scale", 0.95, 1.05),
    ("accumulator", "line_coefficient_m3_per_s_sqrt_pa"): ("scale", 0.8, 1.2),
    ("sensors", "pressure_offset_piston_pa"): ("offset", -0.4e5, 0.4e5),
    ("sensors", "pressure_offset_rod_pa"): ("offset", -0.4e5, 0.4e5),
    ("sensors", "pressure_offset_acc_piston_pa"): ("offset", -0.4e5, 0.4e5),
    ("sensors", "pressure_offset_acc_rod_pa"): ("offset", -0.4e5, 0.4e5),
    ("sensors", "position_offset_m"): ("offset", -0.05e-3, 0.05e-3),
}
#: [chambers] key -> (kind, low, high), drawn per chamber (and per valve for the times)
CHAMBER_BANDS: dict[str, tuple[str, float, float]] = {
    "displacement_m3": ("scale", 0.98, 1.02),
    "leakage_m3_per_s_pa": ("uniform", 0.0, 1e-13),
    "lpv_time_s": ("scale", 0.85, 1.15),
    "hpv_time_s": ("scale", 0.85, 1.15),
    "valve_delay_s": ("uniform", 0.0, 0.3e-3),
}


@dataclass
class Specimen:
    """One rig: ``overrides`` of the config's sections (``{section: {key: value}}``) and
    the chambers' own parameters (``{key: float[2, N_c]}``, bank 0 the piston bank)."""

    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    chambers: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = "design"   # "seed N", a file, or "design" (the model itself)

    @classmethod
    def draw(cls, params: Params, seed: int) -> Specimen:
        """Every parameter of :data:`BANDS` and :data:`CHAMBER_BANDS` drawn for ``seed``
        around the design values of ``params``."""
        rng = np.random.default_rng([0x5EC1, seed])
        over: dict[str, dict[str, Any]] = {}
        for (sec, key), (kind, lo, hi) in BANDS.items():
            base = getattr(getattr(params, sec), key)
            u = float(rng.uniform(lo, hi))
            over.setdefault(sec, {})[key] = (base * u if kind == "scale"
                                             else base + u if kind == "offset" else u)
        # the two frictions are drawn apart, and the design's are 3 % apart: a breakaway
        # (Stribeck) friction below the sliding (Coulomb) one is no cylinder's, so it is
        # at least that (8 of the first 20 seeds drew it below)
        cyl = over["cylinder"]
        cyl["stribeck_friction_n"] = max(cyl["stribeck_friction_n"],
                                         cyl["coulomb_friction_n"])
        design = design_chambers(params)
        ch = {}
        for key, (kind, lo, hi) in CHAMBER_BANDS.items():
            u = rng.uniform(lo, hi, size=design[key].shape)
            ch[key] = design[key] * u if kind == "scale" else u
        return cls(over, ch, f"seed {seed}")

    @classmethod
    def load(cls, path: str | Path, params: Params) -> Specimen:
        """A specimen file: config sections set exactly, and ``[chambers]``."""
        p = Path(path)
        try:
            raw = tomllib.loads(p.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read the specimen: {exc}") from None
        chambers_raw = raw.pop("chambers", {})
        n = params.ddm.chambers_per_bank
        ch = {}
        for key, val in chambers_raw.items():
            if key not in CHAMBER_KEYS:
                raise ConfigError(f"{p}: chambers.{key}: unknown key (known: "
                                  f"{', '.join(CHAMBER_KEYS)})")
            try:
                a = np.array([val["piston"], val["rod"]], dtype=float)
            except (KeyError, TypeError, ValueError):
                raise ConfigError(f"{p}: chambers.{key} needs piston = [...] and rod = "
                                  f"[...], {n} numbers each") from None
            if a.shape != (2, n) or not np.isfinite(a).all() or (a < 0).any():
                raise ConfigError(f"{p}: chambers.{key}: want {n} finite numbers >= 0 per "
                                  "bank")
            ch[key] = a
        spec = cls(raw, ch, str(p))
        spec.rig_params(params)   # the sections checked now, with the config's rules
        return spec

    @classmethod
    def choose(cls, text: str | None, params: Params) -> Specimen | None:
        """``--specimen SEED|FILE``: an integer is a seed, anything else a file."""
        if text is None:
            return None
        try:
            seed = int(text)
        except ValueError:
            return cls.load(text, params)
        if seed < 0:
            raise ConfigError(f"--specimen {text}: a seed must be >= 0")
        return cls.draw(params, seed)

    def rig_params(self, params: Params) -> Params:
        """The rig's parameters: ``params`` with this specimen's sections."""
        if not self.overrides:
            return params
        base = params.to_dict()
        for sec, vals in self.overrides.items():
            if not isinstance(vals, dict) or sec not in base:
                raise ConfigError(f"{self.source}: unknown section [{sec}]")
            base[sec].update(vals)
        return load_params(overrides=base)

    def chamber_table(self, params: Params) -> dict[str, np.ndarray]:
        """Every chamber parameter, the design's where the specimen sets none."""
        return {**design_chambers(params), **self.chambers}

    def as_dict(self, params: Params) -> dict[str, Any]:
        """Every parameter this specimen sets: the sections as in the config, and
        ``chambers`` with a list per bank (JSON- and TOML-shaped)."""
        out: dict[str, Any] = {"source": self.source}
        for sec, vals in self.overrides.items():
            out[sec] = dict(vals)
        out["chambers"] = {k: {"piston": v[0].tolist(), "rod": v[1].tolist()}
                           for k, v in self.chamber_table(params).items()}
        return out


@dataclass
class RigSetup:
    """What makes the rig differ from its model in an offline run: a ``specimen``
    (plant_emulator.specimen), the ``sensors`` (on, with noise seeded by ``seed``, or
    ideal) and chamber ``faults`` (plant_emulator.model.ChamberFault)."""

    specimen: Specimen | None = None
    sensors_on: bool = False
    seed: int = 0
    faults: tuple[ChamberFault, ...] = ()

    def rig_params(self, params: Params) -> Params:
        return params if self.specimen is None else self.specimen.rig_params(params)

    def plant(self, params: Params) -> Plant:
        """The rig's plant: its parameters, its chambers, its faults to come."""
        plant = Plant(self.rig_params(params))
        if self.specimen is not None:
            plant.set_chambers(self.specimen.chamber_table(params))
        for f in self.faults:
            plant.add_fault(f)
        return plant

    def sensors(self, rig_params: Params) -> Sensors:
        return Sensors(rig_params, self.seed, ideal=not self.sensors_on)

    def as_dict(self, params: Params) -> dict[str, Any]:
        return {"specimen": (self.specimen.as_dict(params) if self.specimen is not None
                             else None),
                "sensors": "default" if self.sensors_on else "ideal", "seed": self.seed,
                "chamber_faults": [f.as_dict() for f in self.faults]}


def rig_setup(args: Any, params: Params) -> RigSetup:
    """The rig of ``--sensors``, ``--seed``, ``--specimen`` and ``--chamber-fault``
    (config.args.add_rig_options); ConfigError for a bad specimen or fault."""
    try:
        faults = tuple(ChamberFault.parse(f) for f in getattr(args, "chamber_fault", []))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    n = params.ddm.chambers_per_bank
    for f in faults:
        if f.index >= n:
            raise ConfigError(f"--chamber-fault: chamber {f.index} outside 0..{n - 1}")
    return RigSetup(Specimen.choose(args.specimen, params), args.sensors == "default",
                    args.seed, faults)
