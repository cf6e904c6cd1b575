"""The rig in software: the non-linear drive model as a steppable object.

:class:`Plant` owns the state arrays and advances them with the numba kernel
(:mod:`plant_emulator.kernel`). Its whole input is one mode decision per chamber
(:data:`PUMP`, :data:`IDLE`, :data:`MOTOR`), latched when that chamber passes its decision
angle; a chamber with no decision latched idles. Time advances in whole sample periods
(one shaft advance of 2 pi / N_c) or in steps.

Sample ``k`` is the instant ``k * T_s``. At that instant, in each bank, the chamber
``motor_slot(k)`` is at the decision angle phi_m and ``pump_slot(k)`` at phi_m - pi; a
decision for sample ``k`` must be set before the plant advances from sample ``k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.physics import bulk_modulus, load_storage, static_piston_pressure
from ddhcd_rt.core.timing import BANK_NAMES, IDLE, MODE_NAMES, MOTOR, PUMP, motor_slot, pump_slot
from plant_emulator import kernel as K

__all__ = ["PUMP", "IDLE", "MOTOR", "MODE_NAMES", "Plant", "Measurement", "ChamberFault"]
BANK_PISTON, BANK_ROD = 0, 1

_TABLE_N = 4096
_TABLE_PMAX_PA = 1.0e8


@dataclass(frozen=True)
class Measurement:
    """What the rig measures at a sample instant (SI units, gauge pressures)."""

    sample: int
    time_s: float
    shaft_angle_rad: float
    shaft_speed_rad_s: float
    position_m: float
    velocity_m_s: float          # not measured by the rig; for logs and estimator checks
    pressure_piston_pa: float
    pressure_rod_pa: float
    pressure_acc_piston_pa: float
    pressure_acc_rod_pa: float


def beta_table(params: Params, beta_f: float) -> tuple[np.ndarray, float, float]:
    """Table of 1/beta(p) on a grid uniform in sqrt(p_abs), from the cavitation pressure
    to 1000 bar absolute.

    Returns ``(table, u0, du)`` with ``u = sqrt(p_abs)``; the kernel interpolates linearly.
    """
    o = params.oil
    u0 = math.sqrt(params.ddm.cavitation_pressure_abs_pa)
    u1 = math.sqrt(_TABLE_PMAX_PA)
    u = np.linspace(u0, u1, _TABLE_N)
    beta = bulk_modulus(u * u, beta_f, o.air_fraction, o.air_reference_pressure_pa,
                        o.air_polytropic_exponent)
    return 1.0 / beta, u0, (u1 - u0) / (_TABLE_N - 1)


def pack_params(params: Params) -> np.ndarray:
    """The kernel's parameter vector (see the P_* indices in :mod:`kernel`)."""
    c, a, o, d, vl = (params.cylinder, params.accumulator, params.oil, params.ddm,
                      params.valves)
    P = np.zeros(K.N_PAR)
    # the pumping HPV: closed by Table 2's theta_HP (paper) or by the re-timed angle
    hpv_pump_deg = vl.hpv_pump_closed_deg if vl.physical else d.angle_hpv_pump_deg
    lead = d.valve_lead_rad
    phi_m = d.decision_angle_rad
    two_pi = 2 * math.pi
    vals = {
        K.P_M: c.mass_kg, K.P_K: c.spring_n_per_m, K.P_AP: c.area_piston_m2,
        K.P_AR: c.area_rod_m2, K.P_BC: c.viscous_friction_ns_per_m,
        K.P_FC: c.coulomb_friction_n, K.P_FS: c.stribeck_friction_n,
        K.P_VS: c.stribeck_velocity_m_per_s, K.P_GAM: c.friction_slope_s_per_m,
        K.P_VP0: c.dead_volume_piston_m3, K.P_VR0: c.dead_volume_rod_m3,
        K.P_STROKE: c.stroke_m, K.P_KSTOP: c.end_stop_stiffness_n_per_m,
        K.P_CSTOP: c.end_stop_damping_ns_per_m,
        K.P_VAP: a.volume_piston_m3, K.P_VAR: a.volume_rod_m3, K.P_KAP: a.gas_exponent,
        K.P_PAP0: a.precharge_piston_pa, K.P_PAR0: a.precharge_rod_pa,
        K.P_KV: a.line_coefficient_m3_per_s_sqrt_pa, K.P_PATM: o.atmospheric_pressure_pa,
        K.P_OMEGA: d.omega_rad_s, K.P_VDP: d.displacement_piston_bank_m3,
        K.P_VDR: d.displacement_rod_bank_m3, K.P_KF: d.valve_flow_coefficient_sqrt_pa_s_per_m3,
        K.P_TS: d.valve_time_s, K.P_PL: d.low_pressure_pa, K.P_CRACK: d.crack_pressure_pa,
        K.P_DPL2: d.laminar_pressure_pa ** 2,
        K.P_PMIN: d.cavitation_pressure_abs_pa - o.atmospheric_pressure_pa,
        K.P_KFL: d.lpv_flow_coefficient_sqrt_pa_s_per_m3,
        K.P_PREL: params.relief.pressure_pa, K.P_GREL: params.relief.conductance_m3_per_s_pa,
        K.P_KARNOPP: 1.0 if params.simulation.friction_law == "karnopp" else 0.0,
        K.P_POPPET: 1.0 if vl.physical else 0.0,
        K.P_HACC: vl.hpv_acceleration_per_pa,
        K.P_LACC: vl.lpv_acceleration_per_pa,
        K.P_LSPR: vl.lpv_spring_acceleration,
        # the LPV opens passively below p_L - this: the crack pressure, less the pressure
        # its spring overcomes (a normally open LPV opens while the chamber is still above p_L)
        K.P_LCRACK: (d.crack_pressure_pa - vl.lpv_spring_force_n / vl.lpv_seat_area_m2
                     if vl.physical else d.crack_pressure_pa),
        K.P_DPHOLD: vl.hpv_holding_pressure_pa,
        K.P_FLOAD: c.load_force_n,
        K.P_GBO: vl.blow_off_conductance_m3_per_s_pa,
        K.P_A_LATCH_M: phi_m,
        K.P_A_LATCH_P: (phi_m - math.pi) % two_pi,
        K.P_A_LP: (math.radians(d.angle_lpv_pump_deg) - lead) % two_pi,
        K.P_A_HP: (math.radians(hpv_pump_deg) - lead) % two_pi,
        K.P_A_HM: (math.radians(d.angle_hpv_motor_deg) - lead) % two_pi,
        # chamber 0 sits at the decision angle at t = 0: sample instants are step boundaries
        K.P_THETA0: phi_m,
    }
    for k, v in vals.items():
        P[k] = v
    return P


def equilibrium_piston_pressure(params: Params, x: float, p_rod: float) -> float:
    """Piston pressure (Pa) that holds the load at rest at ``x`` (m) against ``p_rod``."""
    c = params.cylinder
    return static_piston_pressure(x, p_rod, c.spring_n_per_m, c.load_force_n,
                                  c.area_piston_m2, c.area_rod_m2)


def accumulator_oil_at(p: float, v_acc: float, p_pre: float, kappa: float, p_atm: float
                       ) -> float:
    """Oil volume (m^3) in an adiabatic accumulator in equilibrium with gauge pressure ``p``."""
    if p <= p_pre:
        return 0.0
    return v_acc * (1.0 - ((p_pre + p_atm) / (p + p_atm)) ** (1.0 / kappa))


#: the chambers' own parameters a specimen sets ([chambers] of a specimen file), each a
#: list per bank: the kernel's column
CHAMBER_KEYS = {
    "displacement_m3": K.CH_VD,
    "leakage_m3_per_s_pa": K.CH_GLEAK,
    "lpv_time_s": K.CH_TSL,
    "hpv_time_s": K.CH_TSH,
    "valve_delay_s": K.CH_DELAY,
}
FAULT_KINDS = ("lpv-stuck-open", "hpv-stuck-closed", "slow", "leaking")
#: a fault's size when it has none: slow valves take 3x the time; a leak of 5e-12
#: m^3/s/Pa loses about 40 % of a piston-bank pump stroke at 50 bar
FAULT_DEFAULTS = {"slow": 3.0, "leaking": 5e-12}
BANKS = BANK_NAMES


def design_chambers(params: Params) -> dict[str, np.ndarray]:
    """The design's value of every :data:`CHAMBER_KEYS` parameter, float[2, N] each: the
    bank's displacement, no leakage, t_s for both valves, no delay."""
    d, n = params.ddm, params.ddm.chambers_per_bank
    ts = np.full((2, n), d.valve_time_s)
    return {"displacement_m3": np.array([[d.displacement_piston_bank_m3] * n,
                                         [d.displacement_rod_bank_m3] * n]),
            "leakage_m3_per_s_pa": np.zeros((2, n)), "lpv_time_s": ts,
            "hpv_time_s": ts.copy(), "valve_delay_s": np.zeros((2, n))}


@dataclass(frozen=True)
class ChamberFault:
    """A chamber fault of the rig: ``bank`` 0 (piston) or 1 (rod), ``index`` 0-based,
    ``kind`` one of :data:`FAULT_KINDS`, from ``t_s`` (s) on; ``value`` its size (slow:
    the factor on the valve times; leaking: m^3/s/Pa)."""

    bank: int
    index: int
    kind: str
    t_s: float = 0.0
    value: float = 0.0

    @classmethod
    def parse(cls, text: str) -> ChamberFault:
        """``BANK:INDEX:KIND[=VALUE][@T_S]``, e.g. ``piston:3:lpv-stuck-open@5``."""
        body, _, at = text.partition("@")
        parts = body.split(":")
        if len(parts) != 3:
            raise ValueError(f"chamber fault {text!r}: want BANK:INDEX:KIND[=VALUE][@T_S]")
        bank_s, index_s, kind_s = parts
        kind, _, val = kind_s.partition("=")
        if bank_s not in BANKS:
            raise ValueError(f"chamber fault {text!r}: bank must be piston or rod")
        if kind not in FAULT_KINDS:
            raise ValueError(f"chamber fault {text!r}: kind must be one of "
                             f"{', '.join(FAULT_KINDS)}")
        try:
            index = int(index_s)
            t = float(at) if at else 0.0
            value = float(val) if val else FAULT_DEFAULTS.get(kind, 0.0)
        except ValueError:
            raise ValueError(f"chamber fault {text!r}: INDEX an integer, VALUE and T_S "
                             "numbers") from None
        if index < 0 or t < 0 or not math.isfinite(t) or not math.isfinite(value):
            raise ValueError(f"chamber fault {text!r}: INDEX and T_S must be >= 0")
        if kind == "slow" and value < 1.0:
            raise ValueError(f"chamber fault {text!r}: slow needs a factor >= 1")
        if kind == "leaking" and value <= 0.0:
            raise ValueError(f"chamber fault {text!r}: leaking needs a coefficient > 0")
        return cls(BANKS.index(bank_s), index, kind, t, value)

    def as_dict(self) -> dict[str, object]:
        return {"bank": BANKS[self.bank], "index": self.index, "kind": self.kind,
                "t_s": self.t_s, "value": self.value}


class Plant:
    """The full drive: cylinder, accumulators and two DDM banks of N_c chambers.

    ``params.simulation.step_s`` is rounded so that a whole number of steps fills a
    sample period (:attr:`dt`, :attr:`steps_per_sample`).
    """

    def __init__(self, params: Params, *, step_s: float | None = None) -> None:
        self.params = params
        d = params.ddm
        self.n = d.chambers_per_bank
        self.sample_period_s = d.sample_period_s
        target = step_s if step_s is not None else params.simulation.step_s
        self.steps_per_sample = max(1, round(self.sample_period_s / target))
        self.dt = self.sample_period_s / self.steps_per_sample
        self.P = pack_params(params)
        self._tab_ch, self._u0, self._du = beta_table(params, d.bulk_modulus_max_pa)
        self._tab_cyl, _, _ = beta_table(params, params.cylinder.bulk_modulus_max_pa)
        self.mech = np.zeros(6)
        self.chf = np.zeros((2, self.n, K.N_CHF))
        self.chi = np.zeros((2, self.n, K.N_INT), dtype=np.int8)
        self.acc = np.zeros(K.N_ACC)
        self.chp = np.zeros((2, self.n, K.N_CHP))
        self.reset_chambers()
        #: chamber faults to come, (step, bank, index, kind, value), the earliest first
        self._faults: list[tuple[int, int, int, str, float]] = []
        #: the faults that have started: (sample, bank, index, kind)
        self.faults_started: list[tuple[int, int, int, str]] = []
        self.sched = K.event_schedule(self.P, self.n)
        self.ptr = np.zeros(2, dtype=np.int64)
        self.step = 0
        self._empty_trace = np.zeros((0, K.N_TR))
        self.reset()

    # -- the chambers' own parameters ---------------------------------------------------
    def reset_chambers(self) -> None:
        """Every chamber as designed (``design_chambers``), the design poppets, no fault."""
        self.chp[:] = 0.0
        self.chp[:, :, K.CH_ACC] = 1.0
        self.set_chambers(design_chambers(self.params))

    def set_chambers(self, chambers: dict[str, np.ndarray]) -> None:
        """Set the chambers' own parameters (a specimen's): ``chambers`` maps
        :data:`CHAMBER_KEYS` names to float[2, N] arrays (bank 0 the piston bank)."""
        for name, col in CHAMBER_KEYS.items():
            if name in chambers:
                a = np.asarray(chambers[name], dtype=float)
                if a.shape != (2, self.n):
                    raise ValueError(f"chambers.{name}: {a.shape}, want (2, {self.n})")
                self.chp[:, :, col] = a

    def add_fault(self, fault: ChamberFault) -> None:
        """Schedule a chamber fault: from ``fault.t_s`` on, the chamber's physics change
        (lpv-stuck-open, hpv-stuck-closed, slow, leaking: docs/model.md)."""
        if not 0 <= fault.index < self.n:
            raise ValueError(f"chamber index {fault.index} outside 0..{self.n - 1}")
        step = max(0, round(fault.t_s / self.dt))
        self._faults.append((step, fault.bank, fault.index, fault.kind, fault.value))
        self._faults.sort()

    def _start_fault(self, bank: int, i: int, kind: str, value: float) -> None:
        c = self.chp[bank, i]
        # a valve that sticks does so at its next movement: a stroke under way ends as it
        # began (the LPV closes no more, the HPV opens no more)
        if kind == "lpv-stuck-open":
            c[K.CH_LSTUCK] = 1.0
        elif kind == "hpv-stuck-closed":
            c[K.CH_HSTUCK] = 1.0
        elif kind == "slow":
            c[K.CH_TSL] *= value
            c[K.CH_TSH] *= value
            c[K.CH_ACC] /= value * value   # the same travel, at 1/value of the pace
        elif kind == "leaking":
            c[K.CH_GLEAK] += value
        else:  # ChamberFault checks the kind: unreachable
            raise ValueError(kind)
        self.faults_started.append((self.sample, bank, i, kind))

    # -- state ------------------------------------------------------------------------
    def reset(self, position_m: float | None = None, rod_pressure_pa: float | None = None
              ) -> None:
        """Put the drive at rest: all chambers idle at p_L, LPVs open, HPVs closed."""
        p = self.params
        x = p.simulation.initial_position_m if position_m is None else position_m
        pr = p.simulation.initial_rod_pressure_pa if rod_pressure_pa is None else rod_pressure_pa
        pp = equilibrium_piston_pressure(p, x, pr)
        a = p.accumulator
        patm = p.oil.atmospheric_pressure_pa
        self.mech[:] = [x, 0.0, pp, pr,
                        accumulator_oil_at(pp, a.volume_piston_m3, a.precharge_piston_pa,
                                           a.gas_exponent, patm),
                        accumulator_oil_at(pr, a.volume_rod_m3, a.precharge_rod_pa,
                                           a.gas_exponent, patm)]
        self.chf[:, :, K.CP] = p.ddm.low_pressure_pa
        self.chf[:, :, K.LS] = 1.0
        self.chf[:, :, K.HS] = 0.0
        self.chf[:, :, K.LU] = 0.0
        self.chf[:, :, K.HU] = 0.0
        self.chi[:] = 0
        self.chi[:, :, K.LDIR] = 1
        self.chi[:, :, K.HDIR] = -1
        self.acc[:] = 0.0
        self.ptr[:] = 0
        self.step = 0
        self._mech0 = self.mech.copy()

    @property
    def sample(self) -> int:
        """Index of the current sample instant (the last one reached)."""
        return self.step // self.steps_per_sample

    @property
    def time_s(self) -> float:
        return self.step * self.dt

    @property
    def shaft_angle_rad(self) -> float:
        """Shaft angle theta in [0, 2 pi) (chamber 1's local angle, Eq. 7)."""
        return (self.P[K.P_THETA0] + self.P[K.P_OMEGA] * self.time_s) % (2 * math.pi)

    def motor_slot(self, k: int) -> int:
        """0-based index of the chamber at the decision angle phi_m at sample ``k``."""
        return motor_slot(k, self.n)

    def pump_slot(self, k: int) -> int:
        """0-based index of the chamber at phi_m - pi at sample ``k`` (the pump slot)."""
        return pump_slot(k, self.n)

    # -- input --------------------------------------------------------------------------
    def set_decision(self, bank: int, chamber: int, mode: int) -> None:
        """Latch-request ``mode`` for ``chamber`` (0-based) of ``bank``; consumed at its
        next decision angle of that mode (pump: phi_m - pi, motor: phi_m)."""
        if mode == PUMP:
            self.chi[bank, chamber, K.PPEND] = 1
            self.chi[bank, chamber, K.MPEND] = 0
        elif mode == MOTOR:
            self.chi[bank, chamber, K.MPEND] = 1
            self.chi[bank, chamber, K.PPEND] = 0
        elif mode == IDLE:
            self.chi[bank, chamber, K.MPEND] = 0
            self.chi[bank, chamber, K.PPEND] = 0
        else:
            raise ValueError(f"mode must be PUMP (1), IDLE (0) or MOTOR (-1), got {mode!r}")

    def apply_sample_decisions(self, k: int, piston: int, rod: int) -> None:
        """Set one bank-level decision per bank for sample ``k`` (u-bar in {-1, 0, 1}):
        +1 pumps the pump-slot chamber, -1 motors the motor-slot chamber, 0 idles both.

        Call it before the plant advances from sample ``k`` (the latch sits just after the
        sample instant); in the HIL timing it is computed at sample k-1. A decision set
        after its latch has passed waits a whole revolution.
        """
        for bank, u in ((BANK_PISTON, piston), (BANK_ROD, rod)):
            if u == PUMP:
                self.set_decision(bank, self.pump_slot(k), PUMP)
            elif u == MOTOR:
                self.set_decision(bank, self.motor_slot(k), MOTOR)
            else:
                self.set_decision(bank, self.pump_slot(k), IDLE)
                self.set_decision(bank, self.motor_slot(k), IDLE)

    # -- time ---------------------------------------------------------------------------
    def advance_steps(self, n_steps: int, trace: np.ndarray | None = None,
                      trace_bank: int = 0, trace_chamber: int = 0) -> None:
        """Integrate ``n_steps`` fixed steps."""
        tr = self._empty_trace if trace is None else trace
        start = self.step
        end = start + n_steps
        while self._faults and self._faults[0][0] < end:  # a fault starts within: split
            at, bank, i, kind, value = self._faults.pop(0)
            if at > self.step:
                self._advance(at - self.step, tr[self.step - start:at - start]
                              if tr.shape[0] else tr, trace_bank, trace_chamber)
            self._start_fault(bank, i, kind, value)
        if end > self.step or n_steps == 0:   # 0 steps: loads the compiled kernel (a warm-up)
            self._advance(end - self.step, tr[self.step - start:] if tr.shape[0] else tr,
                          trace_bank, trace_chamber)

    def _advance(self, n_steps: int, tr: np.ndarray, trace_bank: int, trace_chamber: int
                 ) -> None:
        self.step = K.advance(self.mech, self.chf, self.chi, self.chp, self.acc, self.P,
                              self.sched, self.ptr, self._tab_ch, self._tab_cyl, self._u0,
                              self._du, self.step, n_steps, self.dt, tr, trace_bank,
                              trace_chamber)

    def advance_samples(self, n: int = 1) -> None:
        """Advance to the sample instant ``n`` samples ahead."""
        self.advance_steps(n * self.steps_per_sample)

    # -- output -------------------------------------------------------------------------
    def measure(self) -> Measurement:
        a = self.params.accumulator
        from ddhcd_rt.core.physics import accumulator_pressure
        return Measurement(
            sample=self.sample, time_s=self.time_s, shaft_angle_rad=self.shaft_angle_rad,
            shaft_speed_rad_s=self.params.ddm.omega_rad_s,
            position_m=float(self.mech[K.X]), velocity_m_s=float(self.mech[K.V]),
            pressure_piston_pa=float(self.mech[K.PP]), pressure_rod_pa=float(self.mech[K.PR]),
            pressure_acc_piston_pa=float(accumulator_pressure(
                self.mech[K.VOP], a.volume_piston_m3, a.precharge_piston_pa, a.gas_exponent,
                self.params.oil.atmospheric_pressure_pa)),
            pressure_acc_rod_pa=float(accumulator_pressure(
                self.mech[K.VOR], a.volume_rod_m3, a.precharge_rod_pa, a.gas_exponent,
                self.params.oil.atmospheric_pressure_pa)),
        )

    def totals(self) -> dict[str, float]:
        """Integrated volumes (m^3) and energies (J) since the last reset: the volumes, the
        work at the bank ports and on the piston, the strokes, the highest spike, and
        every term of :meth:`energy_balance`."""
        a = self.acc
        return {
            "volume_piston_bank_m3": float(a[K.A_VOL_P]),
            "volume_rod_bank_m3": float(a[K.A_VOL_R]),
            "shaft_energy_j": float(a[K.A_SHAFT]),
            "hydraulic_energy_j": float(a[K.A_HYD_P] + a[K.A_HYD_R]),
            "hydraulic_energy_piston_j": float(a[K.A_HYD_P]),
            "hydraulic_energy_rod_j": float(a[K.A_HYD_R]),
            "valve_loss_idle_j": float(a[K.A_VALVE_IDLE]),
            "piston_work_j": float(a[K.A_PISTON]),
            "pump_strokes": float(a[K.A_STROKES_P]),
            "motor_strokes": float(a[K.A_STROKES_M]),
            "relief_volume_m3": float(a[K.A_RELIEF]),
            "max_overshoot_bar": float(a[K.A_OVER]) / 1e5,
            **self.energy_balance(),
        }

    #: the terms of :meth:`energy_balance` that are losses, and those that are stored
    LOSS_TERMS = ("valve_loss_j", "accumulator_line_loss_j", "friction_loss_j",
                  "relief_loss_j")
    STORED_TERMS = ("oil_chambers_j", "oil_cylinder_j", "accumulator_gas_j", "kinetic_j",
                    "spring_j", "load_j", "end_stop_j")

    def energy_balance(self) -> dict[str, float]:
        """Where the shaft's work went since the last reset (J), and what is left over.

        shaft + low-pressure supply = losses (the DDM's valves, the accumulator lines,
        friction, the relief valves) + change of stored energy (compression of the oil in
        the chambers and the cylinder sides, the accumulators' gas, the load's kinetic and
        spring energy, the work against the load force, the end stops).
        ``balance_residual_j`` is the difference, and ``balance_residual`` that as a
        fraction of the shaft work (docs/model.md, "Energy accounting"). Gauge pressures
        throughout: the atmosphere's work on a revolution is zero.
        """
        a, p = self.acc, self.params.cylinder
        m0, m = self._mech0, self.mech
        terms = {
            "low_pressure_supply_j": -float(a[K.A_LP]),
            "valve_loss_j": float(a[K.A_VALVE]),
            "accumulator_line_loss_j": float(a[K.A_ACCL]),
            "friction_loss_j": float(a[K.A_FRIC]),
            "relief_loss_j": float(a[K.A_RELIEF_J]),
            "oil_chambers_j": float(a[K.A_OIL_CH]),
            "oil_cylinder_j": float(a[K.A_OIL_CYL]),
            "accumulator_gas_j": float(a[K.A_GAS]),
            **load_storage(p.mass_kg, p.spring_n_per_m, p.load_force_n, float(m0[K.X]),
                           float(m0[K.V]), float(m[K.X]), float(m[K.V])),
            "end_stop_j": float(a[K.A_STOP]),
        }
        shaft = float(a[K.A_SHAFT])
        out = sum(terms[k] for k in self.LOSS_TERMS + self.STORED_TERMS)
        resid = shaft + terms["low_pressure_supply_j"] - out
        return {**terms, "balance_residual_j": resid,
                "balance_residual": abs(resid) / abs(shaft) if shaft else 0.0}
