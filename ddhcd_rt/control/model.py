"""The DLTI model of the drive (paper Sec. 3, Eqs. 11-29), derived from the parameters.

Pure numpy/scipy (no python-control), so that it can also be evaluated where the design
tools are absent. Time index k is the sample (T_s = 2 pi / (N_c omega)); ``u`` is the
displacement fraction per bank in [-1, 1]; ``ubar`` the modulator's decision in {-1,0,1}.

Layout of the full state (Eq. 28): ``x_t = [x_p (4), x_mp (p), x_mr (p), x_d (2)]`` with
``x_p = [p_p, p_r, v, x] / [p_hat, p_hat, v_hat, x_hat]`` (Eq. 22, normalised),
``x_m`` the last p decisions of each bank (Eq. 24), ``x_d`` the modulator states (Eq. 27).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.gains import C_MEAS as C_MEAS_PHYS
from ddhcd_rt.control.gains import TIMINGS, GainSet
from ddhcd_rt.core.errors import GainError
from ddhcd_rt.core.physics import static_piston_pressure


def _vbar(theta: float) -> float:
    """Normalised chamber volume above TDC, (1 - cos theta)/2."""
    return 0.5 * (1.0 - math.cos(theta))


def fir_taps(params: Params, timing: str = "rig") -> np.ndarray:
    """Per-sample displacement increments Delta-V-bar[j], j = 0..p (Eqs. 11-14).

    ``ubar(k)`` is latched at sample k by the chamber at the decision angle phi_m; tap j is
    the fraction of V_d that chamber moves to the high side between samples k+j and k+j+1,
    within the motoring flow window [TDC, theta_HM] (so the taps sum to eta, Eq. 15 with
    the text's angle theta_HM). The pump stroke of the opposite chamber has nearly the same
    window (Sec. 3.1).

    ``timing="rig"``: phi_m = theta_LM - omega t_s, the rig's decision angle (the closing
    must start a valve time early, docs/model.md). ``timing="paper"``: phi_m = theta_LM
    (the paper's Eq. 12 with instantaneous valves), which gives the paper's 9 delay taps.
    """
    d = params.ddm
    if timing not in TIMINGS:
        raise ValueError(f"timing must be one of {TIMINGS}, got {timing!r}")
    phi = d.decision_angle_rad if timing == "rig" else math.radians(d.angle_lpv_motor_deg)
    th_s = d.sample_angle_rad
    th_end = math.radians(d.angle_hpv_motor_deg)
    a0 = phi - 2 * math.pi  # unwrapped, TDC at 0
    taps = []
    j = 0
    while True:
        lo, hi = a0 + j * th_s, a0 + (j + 1) * th_s
        if lo >= th_end:
            break
        clo, chi = min(max(lo, 0.0), th_end), min(max(hi, 0.0), th_end)
        taps.append(_vbar(chi) - _vbar(clo))
        j += 1
    return np.array(taps)


def utilisation(params: Params) -> float:
    """eta = (1 - cos theta_HM)/2: the motoring stroke's used fraction (Eq. 15, text)."""
    return _vbar(math.radians(params.ddm.angle_hpv_motor_deg))


def bank_gain_m3s(params: Params) -> tuple[float, float]:
    """k_m = V_d N_c f (m^3/s): a bank's flow with every chamber's whole stroke (Eq. 14)."""
    d = params.ddm
    f = d.omega_rad_s / (2 * math.pi)
    return (d.displacement_piston_bank_m3 * d.chambers_per_bank * f,
            d.displacement_rod_bank_m3 * d.chambers_per_bank * f)


@dataclass(frozen=True)
class Normalisation:
    """Maxima of Eq. 22 (SI): states are divided by these."""

    pressure_pa: float
    velocity_m_s: float
    position_m: float

    def P(self, n_p: int = 4) -> np.ndarray:
        """diag of Eq. 22 for 4 plant states, or 6 with the accumulator pressures."""
        v = [self.pressure_pa, self.pressure_pa, self.velocity_m_s, self.position_m]
        return np.diag(v + [self.pressure_pa] * (n_p - 4))

    @classmethod
    def from_params(cls, params: Params) -> Normalisation:
        c = params.control
        return cls(c.pressure_max_pa, c.velocity_max_m_per_s, c.position_max_m)


def cylinder_bulk_modulus(params: Params) -> float:
    """beta of Eq. 20 at the paper's linearisation pressure (Pa)."""
    from ddhcd_rt.core.physics import bulk_modulus

    o = params.oil
    return float(bulk_modulus(params.control.linearisation_pressure_pa + o.atmospheric_pressure_pa,
                              params.cylinder.bulk_modulus_max_pa, o.air_fraction,
                              o.air_reference_pressure_pa, o.air_polytropic_exponent))


def operating_pressures(params: Params, x: float) -> tuple[float, float]:
    """(p_p, p_r) in Pa at rest at position ``x`` with the rod at its reference pressure."""
    c = params.cylinder
    pr = params.control.rod_pressure_reference_pa
    pp = static_piston_pressure(x, pr, c.spring_n_per_m, c.load_force_n, c.area_piston_m2,
                                c.area_rod_m2)
    return pp, pr


def accumulator_linearisation(params: Params, x: float) -> tuple[float, float, float]:
    """(C_Ap, C_Ar, G): the accumulators' hydraulic capacities dV/dp (m^3/Pa) at the
    operating pressures, and the line conductance dQ/d(dp) (m^3/(s Pa)) at
    ``control.accumulator_line_dp_pa``."""
    a, o = params.accumulator, params.oil
    pp, pr = operating_pressures(params, x)
    caps = []
    for p, v, pre in ((pp, a.volume_piston_m3, a.precharge_piston_pa),
                      (pr, a.volume_rod_m3, a.precharge_rod_pa)):
        pabs, preabs = p + o.atmospheric_pressure_pa, pre + o.atmospheric_pressure_pa
        # V_gas = V_A (p_pre/p)^(1/kappa); dV_oil/dp = V_gas / (kappa p), empty below pre-charge
        v_gas = v * (preabs / max(pabs, preabs)) ** (1.0 / a.gas_exponent)
        caps.append(v_gas / (a.gas_exponent * pabs) if p > pre else 1e-15)
    dp = params.control.accumulator_line_dp_pa
    g = a.line_coefficient_m3_per_s_sqrt_pa / (2.0 * math.sqrt(dp))
    return caps[0], caps[1], g


def cylinder_continuous(params: Params, x_lin: float, accumulators: bool = False
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 21 (A_c, B_c) in physical units at piston position ``x_lin`` (m).

    States [p_p, p_r, v, x] (the paper's last entry, printed as a second velocity, is the
    position), with ``accumulators`` also [p_Ap, p_Ar]: the paper's Eq. 20 neglects them,
    but with 3 L at 40/25 bar their capacity is ~250x the oil's (docs/model.md).
    """
    c = params.cylinder
    beta = cylinder_bulk_modulus(params)
    vp = c.dead_volume_piston_m3 + c.area_piston_m2 * x_lin
    vr = c.dead_volume_rod_m3 - c.area_rod_m2 * x_lin
    n = 6 if accumulators else 4
    A = np.zeros((n, n))
    A[0, 2] = -beta / vp * c.area_piston_m2
    A[1, 2] = beta / vr * c.area_rod_m2
    A[2, :4] = [c.area_piston_m2 / c.mass_kg, -c.area_rod_m2 / c.mass_kg,
                -c.viscous_friction_ns_per_m / c.mass_kg, -c.spring_n_per_m / c.mass_kg]
    A[3, 2] = 1.0
    B = np.zeros((n, 2))
    B[0, 0] = beta / vp
    B[1, 1] = beta / vr
    if accumulators:
        cap_p, cap_r, g = accumulator_linearisation(params, x_lin)
        for i, (vol, cap) in enumerate(((vp, cap_p), (vr, cap_r))):
            A[i, i] -= beta / vol * g
            A[i, 4 + i] = beta / vol * g
            A[4 + i, i] = g / cap
            A[4 + i, 4 + i] = -g / cap
    return A, B


def lowest_frequency_position(params: Params, n: int = 201) -> float:
    """The position (m) whose chamber volumes give the lowest oil-spring eigenfrequency
    (Sec. 3.3: "V_p and V_r are chosen as those yielding the lowest eigenfrequency")."""
    xs = np.linspace(0.0, params.cylinder.stroke_m, n)
    # the oil-spring mode of the cylinder alone (Sec. 3.3), accumulators left out
    freqs = [np.abs(np.linalg.eigvals(cylinder_continuous(params, x)[0])).max() for x in xs]
    return float(xs[int(np.argmin(freqs))])


def zoh(A: np.ndarray, B: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (Eq. 23) through the matrix exponential of the
    augmented matrix [[A, B], [0, 0]]."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * ts)
    return E[:n, :n], E[:n, n:]


def c_track(n_p: int) -> np.ndarray:
    """Tracked outputs y = [x_A, p_r] (Eq. 21) of the n_p plant states."""
    C = np.zeros((2, n_p))
    C[0, 3] = C[1, 1] = 1.0
    return C


def c_meas(n_p: int) -> np.ndarray:
    """Measured outputs [p_p, p_r, x] of the n_p plant states."""
    C = np.zeros((3, n_p))
    C[:, :4] = C_MEAS_PHYS
    return C


@dataclass(frozen=True)
class DLTIModel:
    """The discrete model used for design and by the runtime's estimator."""

    kind: str                 # "full" (Eq. 28) or "reduced" (Eq. 29, no DDM dynamics)
    timing: str               # "rig" or "paper" (see fir_taps)
    accumulators: bool        # plant states include p_Ap, p_Ar
    ts: float                 # sample period (s)
    x_lin: float              # linearisation position (m)
    norm: Normalisation
    Ap: np.ndarray            # n_p x n_p normalised cylinder (Eq. 23), n_p = 4 or 6
    Bp: np.ndarray            # n_p x 2, input: flows in m^3/s
    taps_p: np.ndarray        # FIR of each bank in m^3/s per unit decision (k_m * dV)
    taps_r: np.ndarray
    At: np.ndarray            # the design model (full: Eq. 28; reduced: Ap, Bp Pu)
    Bt: np.ndarray
    Ct: np.ndarray            # tracked outputs [x_A, p_r], normalised

    @property
    def n_p(self) -> int:
        """Plant states: 4, or 6 with the accumulators."""
        return self.Ap.shape[0]

    @property
    def p(self) -> int:
        """Delay states per bank (FIR taps beyond tap 0)."""
        return len(self.taps_p) - 1

    @property
    def n_states(self) -> int:
        """States of the design model with integral action (Eq. 31)."""
        return self.At.shape[0] + 2


def build_model(params: Params, kind: str = "full", timing: str | None = None,
                accumulators: bool | None = None) -> DLTIModel:
    """Assemble Eqs. 19-29 from the parameters (``timing`` and ``accumulators`` default
    to ``control.fir_timing`` and ``control.model_accumulators``)."""
    if kind not in ("full", "reduced"):
        raise ValueError(f"kind must be 'full' or 'reduced', got {kind!r}")
    timing = params.control.fir_timing if timing is None else timing
    acc = params.control.model_accumulators if accumulators is None else accumulators
    ts = params.ddm.sample_period_s
    norm = Normalisation.from_params(params)
    x_lin = lowest_frequency_position(params)
    Ac, Bc = cylinder_continuous(params, x_lin, acc)
    n_p = Ac.shape[0]
    Pm = norm.P(n_p)
    Pinv = np.linalg.inv(Pm)
    An, Bn = Pinv @ Ac @ Pm, Pinv @ Bc
    Ap, Bp = zoh(An, Bn, ts)
    dv = fir_taps(params, timing)
    kp, kr = bank_gain_m3s(params)
    taps_p, taps_r = kp * dv, kr * dv
    Ct = c_track(n_p)
    if kind == "reduced":
        eta = utilisation(params)
        Pu = np.diag([kp * eta, kr * eta])  # Eq. 29
        At, Bt = Ap, Bp @ Pu
    else:
        p = len(dv) - 1
        # FIR of each bank (Eq. 24): shift register of the last p decisions
        Amp = np.eye(p, k=-1)
        Bmp = np.zeros((p, 1))
        Bmp[0, 0] = 1.0
        Am = np.block([[Amp, np.zeros((p, p))], [np.zeros((p, p)), Amp]])
        Bm = np.block([[Bmp, np.zeros((p, 1))], [np.zeros((p, 1)), Bmp]])
        Cm = np.block([[taps_p[1:][None, :], np.zeros((1, p))],
                       [np.zeros((1, p)), taps_r[1:][None, :]]])
        Dm = np.diag([taps_p[0], taps_r[0]])
        # modulator (Eq. 27) without its noise input: x_d(k+1) = u(k), ubar = x_d
        Ad, Bd, Cd = np.zeros((2, 2)), np.eye(2), np.eye(2)
        n4, nm = n_p, 2 * p
        At = np.zeros((n4 + nm + 2, n4 + nm + 2))
        At[:n4, :n4] = Ap
        At[:n4, n4:n4 + nm] = Bp @ Cm
        At[:n4, n4 + nm:] = Bp @ Dm @ Cd
        At[n4:n4 + nm, n4:n4 + nm] = Am
        At[n4:n4 + nm, n4 + nm:] = Bm @ Cd
        At[n4 + nm:, n4 + nm:] = Ad
        Bt = np.zeros((n4 + nm + 2, 2))
        Bt[n4 + nm:, :] = Bd
        Ct = np.hstack([c_track(n_p), np.zeros((2, nm + 2))])
    return DLTIModel(kind, timing, acc, ts, x_lin, norm, Ap, Bp, taps_p, taps_r, At, Bt, Ct)


def augment_integral(At: np.ndarray, Bt: np.ndarray, Ct: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 31: x_i(k+1) = x_i(k) + r(k) - C_t x_t(k)."""
    n, m = Bt.shape
    q = Ct.shape[0]
    As = np.block([[At, np.zeros((n, q))], [-Ct, np.eye(q)]])
    Bs = np.vstack([Bt, np.zeros((q, m))])
    return As, Bs


def feedforward_section(params: Params, model: DLTIModel, coulomb: bool = True
                        ) -> dict[str, float]:
    """The gain file's ``feedforward`` section for ``params`` and the design model (the
    same linearisation: beta at the paper's pressure, the accumulator capacities and line
    conductance at x_lin)."""
    c = params.cylinder
    taps_p, taps_r = model.taps_p, model.taps_r
    dv = taps_p / taps_p.sum()
    centroid = float(sum(j * w for j, w in enumerate(dv)))
    cap_p, cap_r, g = accumulator_linearisation(params, model.x_lin)
    acc = model.accumulators
    return {
        "area_piston_m2": c.area_piston_m2, "area_rod_m2": c.area_rod_m2,
        "mass_kg": c.mass_kg, "viscous_ns_per_m": c.viscous_friction_ns_per_m,
        "spring_n_per_m": c.spring_n_per_m,
        "coulomb_n": c.coulomb_friction_n if coulomb else 0.0,
        "friction_slope_s_per_m": c.friction_slope_s_per_m,
        "dead_volume_piston_m3": c.dead_volume_piston_m3,
        "dead_volume_rod_m3": c.dead_volume_rod_m3,
        "bulk_modulus_pa": cylinder_bulk_modulus(params),
        "accumulator_capacity_piston_m3_per_pa": cap_p if acc else 0.0,
        "accumulator_capacity_rod_m3_per_pa": cap_r if acc else 0.0,
        "line_conductance_m3_per_s_pa": g if acc else 0.0,
        "flow_per_fraction_piston_m3_s": float(taps_p.sum()),
        "flow_per_fraction_rod_m3_s": float(taps_r.sum()),
        "lead_s": model.ts * (1.5 + centroid),
        "load_force_n": c.load_force_n,
    }


def check_model(g: GainSet, model: DLTIModel, params: Params | None = None) -> None:
    """Refuse a gain set whose design model is not this controller's own.

    ``model`` is the controller's DLTI model built from its parameters
    (``build_model``): the gain set must have its structure (kind,
    timing, states) and the same matrices, so the stability check in :func:`validate`
    was made with the plant this controller runs, not with one the file brought along.
    With ``params`` (those parameters), a servo set's feedforward must be the one they
    give too (``feedforward_section``; its Coulomb force may be the drive's
    or 0, a design choice): the feedforward is open loop, so a wrong mass or area in it
    leaves the loop stable and only the tracking wrong, which no other check would see.
    """
    d = g.doc["design"]
    if (g.kind, g.timing, g.n_p, g.p) != (model.kind, model.timing, model.n_p, model.p):
        raise GainError(f"model structure {g.kind}/{g.timing}/{g.n_p}+{g.p} differs from "
                        f"this controller's {model.kind}/{model.timing}/{model.n_p}+{model.p}")
    for key, mine in (("A", model.At), ("B", model.Bt), ("C", model.Ct), ("Ap", model.Ap),
                      ("Bp", model.Bp), ("taps_piston_m3s", model.taps_p),
                      ("taps_rod_m3s", model.taps_r)):
        theirs = np.asarray(d[key], dtype=float)
        if theirs.shape != mine.shape or not np.allclose(theirs, mine, rtol=1e-9, atol=1e-15):
            raise GainError(f"design.{key} differs from this controller's design model")
    n = model.norm
    if not np.allclose(g.norm[:4], [n.pressure_pa, n.pressure_pa, n.velocity_m_s,
                                    n.position_m], rtol=1e-12):
        raise GainError("normalisation differs from this controller's")
    if params is not None and g.feedforward is not None:
        mine_ff = feedforward_section(params, model)
        for key, mine_v in mine_ff.items():
            theirs_v = g.feedforward[key]
            allowed = (mine_v, 0.0) if key == "coulomb_n" else (mine_v,)
            if not any(np.isclose(theirs_v, a, rtol=1e-9, atol=1e-15) for a in allowed):
                raise GainError(f"feedforward.{key} differs from this controller's "
                                f"({theirs_v:.6g}, its own {mine_v:.6g})")
