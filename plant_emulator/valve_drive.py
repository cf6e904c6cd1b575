"""Valve-controlled cylinder drives: what the D-DHCD is compared against (``ddhcd energy``).

The rig's cylinder, load and friction (the same parameters and laws as the emulator),
fed through a critically lapped 4/3 proportional valve from one of two supplies:

- ``constant_pressure``: a fixed-displacement pump at the drive's shaft speed into a
  supply line with a relief valve; what the valve does not take goes over the relief;
- ``load_sensing``: a variable pump whose pressure follows the highest load pressure
  (the port the valve feeds) plus a margin, first order; it delivers what the valve takes.

Each metering edge is the orifice law with the valve's rated flow at its rated drop per
edge, Q = x_v Q_N sqrt(dp / dp_N) (regularised at dp = 0 like the DDM's valves); the spool
is a second-order stage. The position loop is the drive's own: the reference velocity
plus a proportional correction, turned into a spool opening by inverting the feeding
edge's orifice law at its nominal drop (velocity feedforward with a constant gain per
direction). Integrated by scipy's LSODA at tight tolerances with the energies as
quadratures; docs/energy.md gives every parameter's source.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.physics import (
    bulk_modulus,
    end_stop_force,
    karnopp_band_acceleration,
    load_storage,
    orifice_flow,
)
from plant_emulator.model import equilibrium_piston_pressure

SUPPLIES = ("constant_pressure", "load_sensing")
# x, v, p_A (piston side), p_B (rod side), p_s (supply), spool x_v, spool speed, and the
# energies: pump, throttling, relief, friction, oil compression, end stops
X, V, PA, PB, PS, XV, VV, E_PUMP, E_THR, E_REL, E_FRIC, E_OIL, E_STOP = range(13)
N_STATE = 13
STICK_BAND_M_S = 1e-4   # Karnopp's stick band and time (the stiff reference's)
STICK_TAU_S = 1e-3
#: the terms of :func:`energy_terms` that are losses, and those that are stored
LOSS_TERMS = ("throttling_loss_j", "relief_loss_j", "friction_loss_j")
STORED_TERMS = ("oil_j", "kinetic_j", "spring_j", "load_j", "end_stop_j")

Jet = Callable[[float], tuple[float, float, float, float]]


@dataclass
class ValveDriveRun:
    """One run: samples every ``dt`` and the energies over the window (J)."""

    supply: str
    kp_per_s: float
    t: np.ndarray
    y: np.ndarray            # [n, N_STATE]
    reference: np.ndarray
    energy: dict[str, float]
    relief_pa: float
    pump_flow_m3_s: float

    def col(self, i: int) -> np.ndarray:
        return self.y[:, i]

    @property
    def error(self) -> np.ndarray:
        return self.y[:, X] - self.reference


class ValveDrive:
    """The drive's equations for one supply; :meth:`run` integrates them."""

    def __init__(self, params: Params, supply: str, kp_per_s: float,
                 relief_pa: float | None = None, pump_flow_m3_s: float | None = None,
                 spool: float | None = None) -> None:
        if supply not in SUPPLIES:
            raise ValueError(f"supply must be one of {SUPPLIES}, got {supply!r}")
        if supply == "constant_pressure" and (relief_pa is None or pump_flow_m3_s is None):
            raise ValueError("a constant-pressure supply needs its relief setting and pump flow")
        self.p, self.supply, self.kp = params, supply, kp_per_s
        self.relief_pa = relief_pa if relief_pa is not None else math.nan
        self.q_pump = pump_flow_m3_s if pump_flow_m3_s is not None else math.nan
        self.spool = spool          # a fixed spool opening (-1..1) instead of the loop
        vd = params.valve_drive
        self.g_edge = vd.rated_flow_m3_s / math.sqrt(vd.rated_pressure_drop_pa)
        self.dpl2 = params.ddm.laminar_pressure_pa ** 2
        self.pmin = params.ddm.cavitation_pressure_abs_pa - params.oil.atmospheric_pressure_pa
        self.w = 2.0 * math.pi * vd.spool_frequency_hz
        self.jet: Jet | None = None
        self.full_flow = (math.nan, math.nan)   # each direction's flow at full opening

    # -- the parts ----------------------------------------------------------------------
    def _beta(self, p: float) -> float:
        o, c = self.p.oil, self.p.cylinder
        return float(bulk_modulus(max(p, self.pmin) + o.atmospheric_pressure_pa,
                                  c.bulk_modulus_max_pa, o.air_fraction,
                                  o.air_reference_pressure_pa, o.air_polytropic_exponent))

    def _edge(self, opening: float, dp: float) -> float:
        """Flow (m^3/s) through a metering edge opened ``opening`` (0..1) under ``dp``."""
        return orifice_flow(self.g_edge * opening, dp, self.dpl2) if opening > 0.0 else 0.0

    def flows(self, xv: float, pa: float, pb: float, ps: float
              ) -> tuple[float, float, float, float]:
        """(Q_PA, Q_AT, Q_PB, Q_BT) in m^3/s for spool ``xv`` (clipped to -1..1)."""
        o = min(1.0, max(-1.0, xv))
        if o >= 0.0:
            return self._edge(o, ps - pa), 0.0, 0.0, self._edge(o, pb)
        return 0.0, self._edge(-o, pa), self._edge(-o, ps - pb), 0.0

    def command(self, t: float, x: float) -> float:
        """The spool command (-1..1): reference velocity plus kp x error, through the
        inverse of the feeding edge at its nominal drop (``nominal_drop``: a constant
        gain per direction; measured pressures in it would feed the load's oscillation
        back into the spool)."""
        if self.spool is not None:
            return self.spool
        assert self.jet is not None
        c = self.p.cylinder
        r, v_ref, _, _ = self.jet(t)
        v_cmd = v_ref + self.kp * (r - x)
        if v_cmd >= 0.0:
            u = c.area_piston_m2 * v_cmd / self.full_flow[0]
            return min(1.0, u)
        return -min(1.0, c.area_rod_m2 * -v_cmd / self.full_flow[1])

    def nominal_drop(self, y0: np.ndarray) -> tuple[float, float]:
        """The feeding edge's pressure drop (Pa) the loop's gain is designed for,
        extending (P -> A) and retracting (P -> B): the load-sensing margin, or the relief
        setting less the side's pressure at the start."""
        vd = self.p.valve_drive
        if self.supply == "load_sensing":
            return vd.load_sensing_margin_pa, vd.load_sensing_margin_pa
        return (max(self.relief_pa - y0[PA], vd.min_edge_pressure_pa),
                max(self.relief_pa - y0[PB], vd.min_edge_pressure_pa))

    def load_pressure(self, xv: float, pa: float, pb: float) -> float:
        """The load-sensing signal: the pressure of the port the valve feeds (0 centred)."""
        if xv > 0.0:
            return pa
        if xv < 0.0:
            return pb
        return 0.0

    # -- the equations ------------------------------------------------------------------
    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        c, vd = self.p.cylinder, self.p.valve_drive
        x, v = y[X], y[V]
        pa, pb, ps = (max(y[i], self.pmin) for i in (PA, PB, PS))
        xv = y[XV]
        q_pa, q_at, q_pb, q_bt = self.flows(xv, pa, pb, ps)
        f_stop = end_stop_force(x, v, c.stroke_m, c.end_stop_stiffness_n_per_m,
                                c.end_stop_damping_ns_per_m)
        f_app = (pa * c.area_piston_m2 - pb * c.area_rod_m2 - c.spring_n_per_m * x
                 - c.load_force_n + f_stop)
        acc = karnopp_band_acceleration(v, f_app, c.mass_kg, c.viscous_friction_ns_per_m,
                                        c.coulomb_friction_n, c.stribeck_friction_n,
                                        c.stribeck_velocity_m_per_s, STICK_BAND_M_S,
                                        STICK_TAU_S)
        f_fric = f_app - c.mass_kg * acc
        va = c.dead_volume_piston_m3 + c.area_piston_m2 * x
        vb = c.dead_volume_rod_m3 - c.area_rod_m2 * x
        dpa = self._beta(pa) / va * (q_pa - q_at - c.area_piston_m2 * v)
        dpb = self._beta(pb) / vb * (q_pb - q_bt + c.area_rod_m2 * v)
        out = np.zeros(N_STATE)
        # a cavitating side holds the vapour pressure (the rig's chambers do the same)
        if y[PA] <= self.pmin and dpa < 0.0:
            dpa = 0.0
        if y[PB] <= self.pmin and dpb < 0.0:
            dpb = 0.0
        q_valve = q_pa + q_pb
        if self.supply == "constant_pressure":
            q_rel = max(ps - self.relief_pa, 0.0) * self.p.relief.conductance_m3_per_s_pa
            dps = self._beta(ps) / vd.supply_volume_m3 * (self.q_pump - q_valve - q_rel)
            if y[PS] <= self.pmin and dps < 0.0:
                dps = 0.0
            out[E_PUMP] = ps * self.q_pump
            out[E_REL] = ps * q_rel
            out[E_OIL] = ps * vd.supply_volume_m3 / self._beta(ps) * dps
        else:
            target = self.load_pressure(xv, pa, pb) + vd.load_sensing_margin_pa
            dps = (target - ps) / vd.load_sensing_time_constant_s
            out[E_PUMP] = ps * q_valve   # flow on demand: the pump gives what the valve takes
        u = self.command(t, x)
        out[X] = v
        out[V] = acc
        out[PA], out[PB], out[PS] = dpa, dpb, dps
        out[XV] = y[VV]
        out[VV] = self.w * self.w * (u - xv) - 2.0 * vd.spool_damping * self.w * y[VV]
        out[E_THR] = q_pa * (ps - pa) + q_at * pa + q_pb * (ps - pb) + q_bt * pb
        out[E_FRIC] = f_fric * v
        out[E_OIL] += (pa * va / self._beta(pa) * dpa + pb * vb / self._beta(pb) * dpb)
        out[E_STOP] = -f_stop * v
        return out

    def initial_state(self, x0: float, p_rod: float) -> np.ndarray:
        """At rest at ``x0`` with the rod side at ``p_rod`` and the piston side holding the
        load; the supply at its relief setting (constant pressure) or its margin above
        the piston side (load sensing)."""
        pa = equilibrium_piston_pressure(self.p, x0, p_rod)
        ps = (self.relief_pa if self.supply == "constant_pressure"
              else pa + self.p.valve_drive.load_sensing_margin_pa)
        y = np.zeros(N_STATE)
        y[X], y[PA], y[PB], y[PS] = x0, pa, p_rod, ps
        return y

    def run(self, jet: Jet, duration_s: float, window_s: tuple[float, float] | None = None,
            dt: float = 2e-3, p_rod0: float | None = None) -> ValveDriveRun:
        """Integrate ``duration_s`` following ``jet`` (the reference's position, velocity,
        acceleration and jerk at t); the energies are those of ``window_s`` (default the
        whole run), from the quadratures at its two ends (the integration stops at each)."""
        self.jet = jet
        y0 = self.initial_state(jet(0.0)[0], self.p.control.rod_pressure_reference_pa
                                if p_rod0 is None else p_rod0)
        self.full_flow = tuple(orifice_flow(self.g_edge, dp, self.dpl2)
                               for dp in self.nominal_drop(y0))
        w0, w1 = window_s or (0.0, duration_s)
        cuts = sorted({0.0, w0, w1, duration_s})
        ts, ys = [], []
        y, at = y0, {0.0: y0}
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            n = max(1, round((b - a) / dt))
            t_eval = np.linspace(a, b, n + 1)
            sol = solve_ivp(self.rhs, (a, b), y, method="LSODA", t_eval=t_eval, rtol=1e-7,
                            atol=_atol(), max_step=5e-4)
            if sol.status < 0:
                raise RuntimeError(f"valve drive ({self.supply}) failed at t={a}: "
                                   f"{sol.message}")
            ts.append(sol.t[:-1] if b < duration_s else sol.t)
            ys.append(sol.y.T[:-1] if b < duration_s else sol.y.T)
            y = sol.y[:, -1].copy()
            at[b] = y
        t = np.concatenate(ts)
        Y = np.concatenate(ys)
        ref = np.array([jet(tt)[0] for tt in t])
        e = energy_terms(self.p, at[w0], at[w1])
        return ValveDriveRun(self.supply, self.kp, t, Y, ref, e, self.relief_pa, self.q_pump)


def _atol() -> np.ndarray:
    a = np.full(N_STATE, 1e-3)      # energies (J)
    a[X], a[V] = 1e-9, 1e-8
    a[PA] = a[PB] = a[PS] = 1.0     # Pa
    a[XV], a[VV] = 1e-7, 1e-4
    return a


def energy_terms(params: Params, y0: np.ndarray, y1: np.ndarray) -> dict[str, float]:
    """Where the pump's work went between the states ``y0`` and ``y1`` (J):
    pump = throttling + relief + friction + change of stored energy (the oil's
    compression, the load's kinetic and spring energy, the work against the load force,
    the end stops) + residual."""
    c = params.cylinder
    d = y1 - y0
    terms = {
        "pump_j": float(d[E_PUMP]),
        "throttling_loss_j": float(d[E_THR]),
        "relief_loss_j": float(d[E_REL]),
        "friction_loss_j": float(d[E_FRIC]),
        "oil_j": float(d[E_OIL]),
        **load_storage(c.mass_kg, c.spring_n_per_m, c.load_force_n, float(y0[X]),
                       float(y0[V]), float(y1[X]), float(y1[V])),
        "end_stop_j": float(d[E_STOP]),
    }
    out = sum(terms[k] for k in LOSS_TERMS + STORED_TERMS)
    resid = terms["pump_j"] - out
    terms["balance_residual_j"] = resid
    terms["balance_residual"] = abs(resid) / abs(terms["pump_j"]) if terms["pump_j"] else 0.0
    return terms
