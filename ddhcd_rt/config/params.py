"""Parameters of the drive: one TOML file, typed frozen dataclasses, strict validation.

The defaults ship as package data (``ddhcd_rt/data/ddhcd.toml``). A user file given with
``--config FILE`` overrides any subset of keys; an unknown section or key, a value of the
wrong type, a non-positive physical quantity or an angle outside [0, 360) stops the load
with a :class:`ConfigError` that names the key and the reason.

All values are SI (m, kg, s, Pa, m^3, N); angles are degrees in the file and the
dataclasses (``*_deg``); pressures are gauge unless the key says ``_abs_``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ddhcd_rt.core.errors import ConfigError

__all__ = [
    "ConfigError",
    "Cylinder",
    "Accumulator",
    "Relief",
    "Oil",
    "DDM",
    "Simulation",
    "Control",
    "Reference",
    "Hil",
    "Valves",
    "ValveDrive",
    "Sensors",
    "Params",
    "load_params",
    "default_params",
]


def _pos(**kw: Any) -> Any:
    return field(metadata={"check": "positive", **kw})


def _nonneg(**kw: Any) -> Any:
    return field(metadata={"check": "nonnegative", **kw})


def _angle() -> Any:
    return field(metadata={"check": "angle"})


def _fraction() -> Any:
    return field(metadata={"check": "fraction"})


def _any() -> Any:
    return field(metadata={})


@dataclass(frozen=True)
class Cylinder:
    """Differential cylinder and load (paper Table 1, Eqs. 1-3)."""

    mass_kg: float = _pos()
    spring_n_per_m: float = _nonneg()
    area_piston_m2: float = _pos()
    area_rod_m2: float = _pos()
    viscous_friction_ns_per_m: float = _nonneg()
    coulomb_friction_n: float = _nonneg()
    stribeck_friction_n: float = _nonneg()
    stribeck_velocity_m_per_s: float = _pos()
    friction_slope_s_per_m: float = _pos()
    dead_volume_piston_m3: float = _pos()
    dead_volume_rod_m3: float = _pos()
    bulk_modulus_max_pa: float = _pos()
    stroke_m: float = _pos()
    end_stop_stiffness_n_per_m: float = _pos()
    end_stop_damping_ns_per_m: float = _nonneg()
    # a constant force against extension (N; e.g. the weight of a vertical load, or < 0
    # for one that pulls): not in the paper (0), the energy case's heavy and light loads
    load_force_n: float = _any()


@dataclass(frozen=True)
class Accumulator:
    """The two damping accumulators and their lines (Eqs. 4-5, corrected)."""

    volume_piston_m3: float = _pos()
    volume_rod_m3: float = _pos()
    gas_exponent: float = _pos()
    precharge_piston_pa: float = _pos()
    precharge_rod_pa: float = _pos()
    line_coefficient_m3_per_s_sqrt_pa: float = _pos()


@dataclass(frozen=True)
class Relief:
    """Pressure-relief valve on each cylinder line (not in the paper; every rig has one)."""

    pressure_pa: float = _pos()
    conductance_m3_per_s_pa: float = _pos()


@dataclass(frozen=True)
class Oil:
    """Entrained-air bulk-modulus law (Andersen & Hansen form, see docs/model.md)."""

    air_fraction: float = _fraction()
    air_reference_pressure_pa: float = _pos()
    air_polytropic_exponent: float = _pos()
    atmospheric_pressure_pa: float = _nonneg()


@dataclass(frozen=True)
class DDM:
    """The digital displacement machine (paper Table 2, Eqs. 6-10)."""

    speed_rpm: float = _pos()
    chambers_per_bank: int = _pos()
    displacement_piston_bank_m3: float = _pos()
    displacement_rod_bank_m3: float = _pos()
    valve_flow_coefficient_sqrt_pa_s_per_m3: float = _pos()
    lpv_flow_coefficient_sqrt_pa_s_per_m3: float = _pos()
    valve_time_s: float = _pos()
    angle_lpv_motor_deg: float = _angle()
    angle_hpv_motor_deg: float = _angle()
    angle_lpv_pump_deg: float = _angle()
    angle_hpv_pump_deg: float = _angle()
    low_pressure_pa: float = _pos()
    bulk_modulus_max_pa: float = _pos()
    crack_pressure_pa: float = _nonneg()
    laminar_pressure_pa: float = _pos()
    cavitation_pressure_abs_pa: float = _pos()

    @property
    def omega_rad_s(self) -> float:
        """Shaft speed in rad/s."""
        return self.speed_rpm * 2.0 * math.pi / 60.0

    @property
    def sample_angle_rad(self) -> float:
        """Sample angle theta_s = 2 pi / N_c (rad)."""
        return 2.0 * math.pi / self.chambers_per_bank

    @property
    def sample_period_s(self) -> float:
        """Sample period T_s = theta_s / omega (s); 2 ms at 1500 rpm and N_c = 20."""
        return self.sample_angle_rad / self.omega_rad_s

    @property
    def valve_lead_rad(self) -> float:
        """Shaft angle travelled while a poppet moves: omega * t_s (rad); 27 deg at 1500 rpm."""
        return self.omega_rad_s * self.valve_time_s

    @property
    def decision_angle_rad(self) -> float:
        """Local angle at which the rig latches a chamber's motor decision (rad).

        The Table 2 angles are *closed-by* angles (docs/model.md, "Valve timing"), so the
        LPV of a motoring stroke starts closing at theta_LM - omega*t_s. That is the last
        moment the decision can act, hence the decision angle phi_m of Eq. 12. The pump
        decision of the same sample goes to the opposite chamber, at phi_m - pi.
        """
        return (math.radians(self.angle_lpv_motor_deg) - self.valve_lead_rad) % (2 * math.pi)


@dataclass(frozen=True)
class Valves:
    """How the rig's poppet valves move (docs/model.md, "Valves"): the emulator's modelling
    choice, so outside the gain sets' fingerprint (the design sees only the angles and t_s).

    ``physical`` (the default): a passive opening is a constant-acceleration poppet driven
    by a force balance (pressure across the seat, the LPV's spring) in its own opening
    time; an active closing takes the paper's t_s; a solenoid holds an HPV shut only up to
    its holding force (a trapped chamber relieves through it); the pumping HPV is closed
    by ``hpv_pump_closed_deg``. ``paper``: one valve time t_s for every movement, an
    unlimited holding force and Table 2's theta_HP (the reproduction of the paper).
    """

    model: str = field(metadata={"check": "choice", "choices": ("physical", "paper")})
    hpv_seat_diameter_m: float = _pos()
    hpv_lift_m: float = _pos()
    hpv_moving_mass_kg: float = _pos()
    hpv_holding_force_n: float = _pos()       # the solenoid's force on a closed HPV
    hpv_pump_closed_deg: float = _angle()     # the pumping HPV is closed by this angle
    blow_off_conductance_m3_per_s_pa: float = _pos()  # a held HPV pushed off its seat
    lpv_seat_diameter_m: float = _pos()
    lpv_lift_m: float = _pos()
    lpv_moving_mass_kg: float = _pos()
    lpv_spring_force_n: float = _nonneg()     # normally open LPV: its spring opens it

    @property
    def physical(self) -> bool:
        return self.model == "physical"

    @property
    def hpv_seat_area_m2(self) -> float:
        return math.pi * self.hpv_seat_diameter_m ** 2 / 4.0

    @property
    def lpv_seat_area_m2(self) -> float:
        return math.pi * self.lpv_seat_diameter_m ** 2 / 4.0

    @property
    def hpv_acceleration_per_pa(self) -> float:
        """Opening acceleration of the HPV (lift fractions per s^2) per Pa of chamber
        pressure above the manifold: seat area / (moving mass x lift)."""
        return self.hpv_seat_area_m2 / (self.hpv_moving_mass_kg * self.hpv_lift_m)

    @property
    def lpv_acceleration_per_pa(self) -> float:
        """Opening acceleration of the LPV (lift fractions per s^2) per Pa of chamber
        pressure below p_L."""
        return self.lpv_seat_area_m2 / (self.lpv_moving_mass_kg * self.lpv_lift_m)

    @property
    def lpv_spring_acceleration(self) -> float:
        """The LPV spring's opening acceleration (lift fractions per s^2)."""
        return self.lpv_spring_force_n / (self.lpv_moving_mass_kg * self.lpv_lift_m)

    @property
    def hpv_holding_pressure_pa(self) -> float:
        """Chamber overpressure (Pa) above which a held HPV is pushed off its seat
        (holding force / seat area); the paper model: unlimited."""
        if not self.physical:
            return math.inf
        return self.hpv_holding_force_n / self.hpv_seat_area_m2


@dataclass(frozen=True)
class ValveDrive:
    """The valve-controlled drives of the energy case (``ddhcd energy``, docs/energy.md):
    the same cylinder and load, fed through a 4/3 proportional valve from a fixed pump
    with a relief valve (constant pressure) or a load-sensing pump. Not this drive's
    physics: outside the fingerprint."""

    rated_flow_m3_s: float = _pos()            # per metering edge at the rated drop
    rated_pressure_drop_pa: float = _pos()     # per metering edge (catalogue convention)
    spool_frequency_hz: float = _pos()         # second-order spool: natural frequency
    spool_damping: float = _pos()              # and damping ratio
    supply_volume_m3: float = _pos()           # pump line and valve block
    pump_flow_margin: float = _pos()           # fixed pump: the motion's peak flow x this
    relief_margin_pa: float = _nonneg()        # relief above the motion's highest supply need
    load_sensing_margin_pa: float = _pos()     # LS: supply = load pressure + this
    load_sensing_time_constant_s: float = _pos()  # LS pump's pressure response
    min_edge_pressure_pa: float = _pos()       # the feedforward's floor on an edge's drop


@dataclass(frozen=True)
class Simulation:
    """Integration settings and the initial state."""

    step_s: float = _pos()
    initial_position_m: float = _nonneg()
    initial_rod_pressure_pa: float = _pos()
    # the rig's friction law (docs/model.md, "Holding"): tanh (Eq. 2 as printed, no
    # stiction) or karnopp (Eq. 2 as the slip law, a true stick below the break-away
    # force); the emulator's modelling choice, so outside the gain sets' fingerprint
    friction_law: str = field(default="karnopp",
                              metadata={"check": "choice", "choices": ("tanh", "karnopp")})


@dataclass(frozen=True)
class Control:
    """Control design inputs (Eqs. 19-34) and the pressure reference."""

    fir_timing: str = field(metadata={"check": "choice", "choices": ("rig", "paper")})
    model_accumulators: bool = _any()
    accumulator_line_dp_pa: float = _pos()
    rod_pressure_reference_pa: float = _pos()
    linearisation_pressure_pa: float = _pos()
    position_max_m: float = _pos()
    velocity_max_m_per_s: float = _pos()
    pressure_max_pa: float = _pos()
    q_integral_position: float = _nonneg()
    q_integral_pressure: float = _nonneg()
    r_piston: float = _pos()
    r_rod: float = _pos()
    tracking: str = field(default="servo",
                          metadata={"check": "choice", "choices": ("paper", "servo")})


@dataclass(frozen=True)
class Reference:
    """The position reference (name or CSV path) and its shape parameters."""

    name: str = _any()
    mean_position_m: float = _nonneg()
    amplitude_m: float = _nonneg()
    frequency_hz: float = _pos()
    fade_in_s: float = _nonneg()            # sine: the amplitude's smooth rise from 0
    prefilter_s: float = _nonneg()          # step: the prefilter's time constant (4 poles)
    velocity_max_m_s: float = _pos()        # move: the S-curve's limits
    acceleration_max_m_s2: float = _pos()
    jerk_max_m_s3: float = _pos()


@dataclass(frozen=True)
class Hil:
    """Timing of the loop on the bus (both nodes read these; not part of the physics, so
    not in the fingerprint)."""

    valve_margin_s: float = _pos()           # a command must be at the rig this long
    #                                          before its sample instant (valve driver)
    sample_timeout_samples: float = _pos()   # controller: HOLD after this many periods
    #                                          without a complete sample
    resume_samples: int = _pos()             # controller: good samples before RUN again
    plan_horizon: int = _pos()               # modes per bank in a command: the decision
    #                                          and the plan for the samples after it
    idled_hold: int = _pos()                 # controller: HOLD when the rig idled this
    #                                          many of the last 50 samples
    spin_s: float = _nonneg()                # controller: poll the bus from this long
    #                                          before a sample is due until it is in
    #                                          (0: sleep in the receive call)
    bus_bitrate_bit_s: float = _pos()        # the CAN bus's bit rate: the drive's frames
    #                                          must fit it (checked at load)

@dataclass(frozen=True)
class Sensors:
    """The rig's sensors (docs/model.md, "Sensors"): what the emulator adds to the true
    signals, and what the controller's estimator assumes of them (its measurement
    covariance). Not in the fingerprint: like the LQR weights, a gain set designed for
    other sensor figures is still for this drive. ``--sensors ideal`` switches the
    emulator's off; the offsets are a specimen's (0 here: a calibrated sensor)."""

    pressure_noise_pa: float = _nonneg()         # white noise, RMS, each transducer
    pressure_bandwidth_hz: float = _pos()        # first-order lag of the transducer
    pressure_offset_piston_pa: float = _any()    # zero offset of each transducer
    pressure_offset_rod_pa: float = _any()
    pressure_offset_acc_piston_pa: float = _any()
    pressure_offset_acc_rod_pa: float = _any()
    position_noise_m: float = _nonneg()          # white noise, RMS
    position_resolution_m: float = _nonneg()     # the reading's step (0: continuous)
    position_offset_m: float = _any()
    encoder_counts_per_rev: int = _pos()         # the shaft encoder's counts (quadrature)


@dataclass(frozen=True)
class Params:
    """All parameters of one drive; ``fingerprint()`` identifies them for gain files."""

    cylinder: Cylinder
    accumulator: Accumulator
    relief: Relief
    oil: Oil
    ddm: DDM
    simulation: Simulation
    control: Control
    reference: Reference
    hil: Hil
    valves: Valves
    valve_drive: ValveDrive
    sensors: Sensors

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain dict, TOML-shaped."""
        return dataclasses.asdict(self)

    # the LQR weights only shape the response: a gain set designed with other weights is
    # still for this drive, and an engineer must be able to upload it
    TUNING_KEYS = ("q_integral_position", "q_integral_pressure", "r_piston", "r_rod",
                   "tracking")

    def fingerprint(self) -> str:
        """SHA-256 (hex, 16 chars) over what a gain set must have been designed for: the
        physical sections and the design model (control without its LQR weights).

        Left out: the simulation, reference, hil, valves and valve_drive sections (a gain
        set stays valid when only the step size, the reference, the bus timing, the
        emulator's valve model or the energy case's valve drives change) and the weights
        (``TUNING_KEYS``).
        """
        d = {s: dataclasses.asdict(getattr(self, s))
             for s in ("cylinder", "accumulator", "relief", "oil", "ddm", "control")}
        for k in self.TUNING_KEYS:
            del d["control"][k]
        blob = json.dumps(d, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def validate(self) -> None:
        """Cross-field checks that a single key cannot express."""
        self._check_wire()
        c, d, s = self.cylinder, self.ddm, self.simulation
        if d.chambers_per_bank % 2:
            raise ConfigError("ddm.chambers_per_bank: must be even (the pump slot is the "
                              "chamber opposite the motor slot)")
        if c.stroke_m * c.area_rod_m2 >= c.dead_volume_rod_m3:
            raise ConfigError("cylinder.stroke_m: rod-side volume V_r,0 - A_r*stroke must stay "
                              f"positive (stroke < {c.dead_volume_rod_m3 / c.area_rod_m2:.4f} m)")
        if not 0.0 <= s.initial_position_m <= c.stroke_m:
            raise ConfigError("simulation.initial_position_m: must lie within [0, stroke_m]")
        if s.step_s > d.sample_period_s:
            raise ConfigError("simulation.step_s: larger than the sample period")
        if self.hil.spin_s >= d.sample_period_s:
            raise ConfigError(f"hil.spin_s: must be less than the sample period "
                              f"({d.sample_period_s * 1e3:g} ms at this speed)")
        if self.hil.valve_margin_s >= d.sample_period_s / 2:
            raise ConfigError(f"hil.valve_margin_s: must be less than half the sample period "
                              f"({d.sample_period_s * 1e3:g} ms at this speed)")
        if d.valve_lead_rad >= d.sample_angle_rad * d.chambers_per_bank / 4:
            raise ConfigError("ddm.valve_time_s: the poppet travel spans more than a quarter "
                              "revolution at this speed")
        self._check_bus_load()

    #: the most of its bit rate the drive's frames may take: room for the frames that are
    #: not cyclic (gain transfers, a tool) and for error frames' retransmissions
    MAX_BUS_LOAD = 0.8

    def _check_bus_load(self) -> None:
        """The drive's cyclic frames, worst-case bit stuffing, at this sample rate, against
        ``hil.bus_bitrate_bit_s`` (at 1500 rpm 40 chambers a bank put four frames into
        every 1 ms sample: 121 % of 500 kbit/s)."""
        from ddhcd_rt.wire.protocol import Codec, bus_load

        rate = self.hil.bus_bitrate_bit_s
        bl = bus_load(Codec(), (int(rate),), sample_period_s=self.ddm.sample_period_s)
        load = bl["bits_per_second"] / rate
        if load > self.MAX_BUS_LOAD:
            raise ConfigError(
                f"hil.bus_bitrate_bit_s: the drive's frames take {bl['bits_per_second'] / 1e3:.0f}"
                f" kbit/s ({load:.0%} of {rate / 1e3:g} kbit/s, worst-case bit stuffing) at "
                f"{self.ddm.speed_rpm:g} rpm and {self.ddm.chambers_per_bank} chambers a "
                f"bank; at most {self.MAX_BUS_LOAD:.0%}: a faster bus, fewer chambers or a "
                "lower speed")

    def _check_wire(self) -> None:
        """What the wire protocol (the DBC) must be able to carry: the plan's length, the
        shaft speed, positions over the whole stroke, pressures up to the relief setting
        (the transducer range), one status frame per cycle. (Chamber numbers are not on
        the wire since the commands carry modes: the chamber follows from the sample.)"""
        from ddhcd_rt.wire.protocol import wire_limits

        w = wire_limits()
        c, d = self.cylinder, self.ddm
        checks = (
            ("hil.plan_horizon", self.hil.plan_horizon <= w.max_plan,
             f"{self.hil.plan_horizon}: VALVE_CMD carries {w.max_plan} modes per bank"),
            ("ddm.speed_rpm", d.speed_rpm <= w.max_speed_rpm,
             f"{d.speed_rpm:g}: SHAFT carries up to {w.max_speed_rpm:g} rpm"),
            ("ddm.speed_rpm", d.sample_period_s <= w.max_sample_period_s,
             f"{d.speed_rpm:g}: the sample period {d.sample_period_s * 1e3:g} ms is longer "
             f"than the status cycle ({w.max_sample_period_s * 1e3:g} ms)"),
            ("cylinder.stroke_m", c.stroke_m <= w.max_position_m,
             f"{c.stroke_m:g}: POSITION carries up to {w.max_position_m * 1e3:g} mm"),
            ("relief.pressure_pa", self.relief.pressure_pa <= w.max_pressure_pa,
             f"{self.relief.pressure_pa:g}: PRESSURE carries up to "
             f"{w.max_pressure_pa / 1e5:g} bar, and the transducer range must cover the "
             "relief setting"),
        )
        for key, ok, why in checks:
            if not ok:
                raise ConfigError(f"{key}: more than the wire protocol can carry: {why}")


_SECTIONS: dict[str, type] = {
    "cylinder": Cylinder,
    "accumulator": Accumulator,
    "relief": Relief,
    "oil": Oil,
    "ddm": DDM,
    "simulation": Simulation,
    "control": Control,
    "reference": Reference,
    "hil": Hil,
    "valves": Valves,
    "valve_drive": ValveDrive,
    "sensors": Sensors,
}


def _coerce(section: str, f: dataclasses.Field[Any], value: Any) -> Any:
    key = f"{section}.{f.name}"
    typ = f.type if isinstance(f.type, type) else {"float": float, "int": int, "str": str,
                                                    "bool": bool}[str(f.type)]
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
    elif typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {type(value).__name__} {value!r}")
    elif typ is str and not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string, got {type(value).__name__} {value!r}")
    elif typ is bool and not isinstance(value, bool):
        raise ConfigError(f"{key}: expected true or false, got {type(value).__name__} "
                          f"{value!r}")
    check = f.metadata.get("check")
    if check == "positive" and not value > 0:
        raise ConfigError(f"{key}: must be positive, got {value!r}")
    if check == "nonnegative" and not value >= 0:
        raise ConfigError(f"{key}: must be >= 0, got {value!r}")
    if check == "angle" and not 0.0 <= value < 360.0:
        raise ConfigError(f"{key}: angle must lie in [0, 360) degrees, got {value!r}")
    if check == "choice" and value not in f.metadata["choices"]:
        raise ConfigError(f"{key}: must be one of {', '.join(f.metadata['choices'])}, "
                          f"got {value!r}")
    if check == "fraction" and not 0.0 <= value < 1.0:
        raise ConfigError(f"{key}: must lie in [0, 1), got {value!r}")
    return value


def _merge(base: dict[str, Any], override: dict[str, Any], origin: str) -> dict[str, Any]:
    out = {k: dict(v) for k, v in base.items()}
    for sec, vals in override.items():
        if sec not in _SECTIONS:
            raise ConfigError(f"{origin}: unknown section [{sec}] (known: "
                              f"{', '.join(_SECTIONS)})")
        if not isinstance(vals, dict):
            raise ConfigError(f"{origin}: [{sec}] must be a table")
        names = {f.name for f in dataclasses.fields(_SECTIONS[sec])}
        for k, v in vals.items():
            if k not in names:
                raise ConfigError(f"{sec}.{k}: unknown key ({origin})")
            out.setdefault(sec, {})[k] = v
    return out


def _build(raw: dict[str, Any]) -> Params:
    sections = {}
    for sec, cls in _SECTIONS.items():
        vals = raw.get(sec, {})
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name not in vals:
                raise ConfigError(f"{sec}.{f.name}: missing")
            kw[f.name] = _coerce(sec, f, vals[f.name])
        sections[sec] = cls(**kw)
    p = Params(**sections)
    p.validate()
    return p


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (TOML is UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def _defaults_raw() -> dict[str, Any]:
    text = resources.files("ddhcd_rt").joinpath("data/ddhcd.toml").read_text()
    return tomllib.loads(text)


def default_params() -> Params:
    """The shipped defaults (paper values plus this project's decisions)."""
    return _build(_defaults_raw())


def load_params(path: str | Path | None = None, overrides: dict[str, Any] | None = None
                ) -> Params:
    """Load the defaults, then ``path`` (a TOML file), then ``overrides`` (a nested dict).

    Raises :class:`ConfigError` naming the offending key.
    """
    raw = _defaults_raw()
    if path is not None:
        raw = _merge(raw, _read_toml(Path(path)), str(path))
    if overrides:
        raw = _merge(raw, overrides, "overrides")
    return _build(raw)
