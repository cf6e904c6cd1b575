"""Reference solution of the same drive equations with scipy's stiff solver.

Independent of the fixed-step kernel in everything but the elemental laws
(:mod:`ddhcd_rt.core.physics`): the continuous states are integrated by
``scipy.integrate.solve_ivp`` (Radau, tight tolerances) with the exact bulk-modulus law
(no table); the valve logic is event driven: angle events (closing starts, decision
latches) split the integration at their exact times, passive openings and hold releases
are located by the solver's root finding, and poppet travel ends are kinks that also
split it. Each chamber has its own parameters and faults, the plant's (``Plant.chp``:
displacement, leakage, valve times and delays, the passive openings' pace, stuck
valves; a fault starts at the first sample at or after its time). The right-hand side is
compiled (numba, :func:`_rhs_core`), the events and the Jacobian are numpy; slow still
(Radau splits at every valve event), so it serves tests and the benchmark over short runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba as nb
import numpy as np
from scipy.integrate import solve_ivp
from scipy.sparse import csc_matrix

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.physics import (
    accumulator_pressure,
    bulk_modulus,
    end_stop_force,
    friction_force,
    karnopp_band_acceleration,
    orifice_dflow,
    orifice_flow,
    poppet_opening_acceleration,
    poppet_position,
    poppet_progress,
)
from plant_emulator import kernel as K
from plant_emulator.model import Plant, pack_params

# extra quadrature states after the mechanical, chamber-pressure and poppet states
Q_VOL_P, Q_VOL_R, Q_SHAFT = range(3)

Decide = Callable[[int], tuple[int, int]]

# the pressure rules (rows of ``_margins``): HPV hold release, HPV and LPV passive
# openings, and (physical valves) an LPV or HPV poppet reaching its full lift
R_HREL, R_HOPEN, R_LOPEN, R_LFULL, R_HFULL = range(5)


# -- the compiled right-hand side -----------------------------------------------------------
# the elemental laws compiled for the reference: IEEE arithmetic (no fastmath: the reference
# is the accurate one), cached like the kernel's
_jit = nb.njit(cache=True, nogil=True)
_flow = _jit(orifice_flow)
_beta = _jit(bulk_modulus)
_stop = _jit(end_stop_force)
_acc_p = _jit(accumulator_pressure)
_position = _jit(poppet_position)
_push = _jit(poppet_opening_acceleration)


@_jit
def _rhs_core(t, y, out, P, chp, chi, s0, rate, t0, tsv, ode, n, beta_ch, beta_cyl,
              air_eps, air_p0, air_kappa):
    """dy/dt of everything but the piston's acceleration into ``out`` (zeroed here);
    returns the force (N) on the piston but friction, for :meth:`ReferenceSolver._accel`.
    The state layout is the solver's: [6 mechanical | 2n chamber pressures | 2n LPV and 2n
    HPV openings and speeds (the poppets on their force balance) | 3 quadratures]."""
    pc0 = 6
    yl, ul, yh, uh, q = pc0 + 2 * n, pc0 + 4 * n, pc0 + 6 * n, pc0 + 8 * n, pc0 + 10 * n
    out[:] = 0.0
    patm, dpl2, pmin = P[K.P_PATM], P[K.P_DPL2], P[K.P_PMIN]
    omega = P[K.P_OMEGA]
    x, v = y[K.X], y[K.V]
    shaft = 0.0
    qbank = np.zeros(2)
    for b in range(2):
        pm = y[K.PP + b]
        for i in range(n):
            r = b * n + i
            theta = P[K.P_THETA0] + omega * t + 2.0 * math.pi * i / n
            vd = chp[b, i, K.CH_VD]
            vol = 0.5 * vd * (1.0 - math.cos(theta)) + vd
            vdot = 0.5 * vd * omega * math.sin(theta)
            raw = y[pc0 + r]
            pc = max(raw, pmin)
            # the openings: a poppet on its force balance, else its time law
            if ode[b, i, 0]:
                xl = min(max(y[yl + r], 0.0), 1.0)
            else:
                s = s0[b, i, 0] + rate[b, i, 0] * (t - t0[b, i, 0]) / tsv[b, i, 0]
                xl = _position(min(max(s, 0.0), 1.0))
            if ode[b, i, 1]:
                xh = min(max(y[yh + r], 0.0), 1.0)
            else:
                s = s0[b, i, 1] + rate[b, i, 1] * (t - t0[b, i, 1]) / tsv[b, i, 1]
                xh = _position(min(max(s, 0.0), 1.0))
            qh = _flow(xh / P[K.P_KF], pm - pc, dpl2)
            over = pc - pm - P[K.P_DPHOLD]
            if chi[b, i, K.HDIR] < 0 and chi[b, i, K.HHOLD] != 0 and over > 0.0:
                qh -= P[K.P_GBO] * over                  # a held HPV's blow-off
            # the LPV, each chamber's leakage to low pressure, and its relief (a shut HPV)
            ql = (_flow(xl / P[K.P_KFL], pc - P[K.P_PL], dpl2)
                  + chp[b, i, K.CH_GLEAK] * (pc - P[K.P_PL])
                  + P[K.P_GREL] * max(pc - K.CHAMBER_RELIEF_PA, 0.0))
            beta_c = _beta(pc + patm, beta_ch, air_eps, air_p0, air_kappa)
            dpc = beta_c / vol * (qh - ql - vdot)
            # a cavitating chamber holds the vapour pressure: it cannot fall below it (the
            # kernel clamps its state the same way)
            if raw <= pmin and dpc < 0.0:
                dpc = 0.0
            out[pc0 + r] = dpc
            qbank[b] -= qh
            shaft -= pc * vdot
            # the poppets pushed open: semi-free masses, never pushed back (the flow holds
            # them)
            pace = chp[b, i, K.CH_ACC]
            al = _push(P[K.P_PL] - pc, P[K.P_LACC], P[K.P_LSPR]) * pace
            ah = _push(pc - pm, P[K.P_HACC], 0.0) * pace
            if ode[b, i, 0]:
                u = y[ul + r]
                out[yl + r] = u
                if u > 0.0 or al > 0.0:
                    out[ul + r] = al
            if ode[b, i, 1]:
                u = y[uh + r]
                out[yh + r] = u
                if u > 0.0 or ah > 0.0:
                    out[uh + r] = ah
    f_app = (y[K.PP] * P[K.P_AP] - y[K.PR] * P[K.P_AR] - P[K.P_K] * x - P[K.P_FLOAD]
             + _stop(x, v, P[K.P_STROKE], P[K.P_KSTOP], P[K.P_CSTOP]))
    out[K.X] = v
    for b in range(2):
        man = K.PP + b
        if b == 0:
            vacc, ppre = P[K.P_VAP], P[K.P_PAP0]
            vman, qpist = P[K.P_VP0] + P[K.P_AP] * x, -P[K.P_AP] * v
        else:
            vacc, ppre = P[K.P_VAR], P[K.P_PAR0]
            vman, qpist = P[K.P_VR0] - P[K.P_AR] * x, P[K.P_AR] * v
        vo = y[K.VOP + b]
        pacc = _acc_p(vo, vacc, ppre, P[K.P_KAP], patm)
        pmb = max(y[man], pmin)
        qa = _flow(P[K.P_KV], pmb - pacc, dpl2) if (vo > 0.0 or pmb > pacc) else 0.0
        beta_m = _beta(pmb + patm, beta_cyl, air_eps, air_p0, air_kappa)
        qrel = max(pmb - P[K.P_PREL], 0.0) * P[K.P_GREL]
        out[man] = beta_m / vman * (qbank[b] - qa - qrel + qpist)
        out[K.VOP + b] = qa
    out[q + Q_VOL_P] = qbank[0]
    out[q + Q_VOL_R] = qbank[1]
    out[q + Q_SHAFT] = shaft
    return f_app



class ReferenceSolver:
    """Event-driven stiff integration of the drive; same inputs and outputs as Plant.

    A poppet moves in one of two ways: on a time law (an active closing or reopening, and
    every movement of the paper's valves: the progress runs at 1/t_s), or, pushed open
    passively with the physical valves, by its force balance as two more states of the
    ODE (opening and its speed), until it reaches its full lift.
    """

    def __init__(self, params: Params, rtol: float = 1e-7, atol_pa: float = 1.0) -> None:
        self.params = params
        self.plant = Plant(params)  # only for the initial state and slot arithmetic
        self.n = params.ddm.chambers_per_bank
        self.P = pack_params(params)
        self.rtol = rtol
        n = self.n
        self.PC, self.YL, self.UL, self.YH, self.UH, self.Q = (6 + 2 * n * j for j in range(6))
        self.ny = self.Q + 3
        atol = np.full(self.ny, atol_pa)
        atol[K.X] = 1e-10
        atol[K.V] = 1e-9
        atol[K.VOP] = atol[K.VOR] = 1e-13
        atol[self.YL:self.Q] = 1e-6       # openings (fractions of the lift) and speeds
        atol[self.Q:] = [1e-13, 1e-13, 1e-6]
        self.atol = atol
        self.rhs_calls = 0

    # -- valves ---------------------------------------------------------------------------
    def _raw(self, t: float) -> np.ndarray:
        """Travel progress [2, N, 2] on the time law, unclipped: beyond the end a poppet
        leaves from is the delay before it moves (the kernel's ``_start``)."""
        return self.s0 + self.rate * (t - self.t0) / self.tsv

    def _s(self, t: float) -> np.ndarray:
        """Travel progress [2, N, 2] (LPV, HPV) of the valves on their time law."""
        return np.clip(self._raw(t), 0.0, 1.0)

    def _openings(self, t: float, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LPV and HPV openings [2, N]: the time law, or the poppet states."""
        x = poppet_position(self._s(t))
        n = self.n
        yl = y[self.YL:self.YL + 2 * n].reshape(2, n)
        yh = y[self.YH:self.YH + 2 * n].reshape(2, n)
        xl = np.where(self.ode[..., 0], np.clip(yl, 0.0, 1.0), x[..., 0])
        xh = np.where(self.ode[..., 1], np.clip(yh, 0.0, 1.0), x[..., 1])
        return xl, xh

    def _poppet_accel(self, pc: np.ndarray, pm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Force-balance accelerations [2, N] of the LPV and HPV poppets (lift fractions
        per s^2), the kernel's law (``physics.poppet_opening_acceleration``)."""
        P = self.P
        pace = self.chp[:, :, K.CH_ACC]
        al = poppet_opening_acceleration(P[K.P_PL] - pc, P[K.P_LACC], P[K.P_LSPR]) * pace
        ah = poppet_opening_acceleration(pc - pm, P[K.P_HACC], 0.0) * pace
        return al, ah

    def _held(self) -> np.ndarray:
        """HPVs the solenoid holds shut [2, N] (their blow-off is live)."""
        return (self.chi[:, :, K.HDIR] < 0) & (self.chi[:, :, K.HHOLD] != 0)

    # -- continuous part ------------------------------------------------------------------
    #: Karnopp's stick band for the continuous solver (m/s): inside it, a piston whose
    #: other forces stay below the break-away force is pulled to rest within STICK_TAU_S
    STICK_BAND_M_S = 1e-4
    STICK_TAU_S = 1e-3

    def _accel(self, v: float, f_app: float) -> float:
        """dv/dt (m/s^2) under the forces ``f_app`` (N) and friction: Eq. 2 (tanh), or the
        Karnopp model with its stick band (``physics.karnopp_band_acceleration``)."""
        P = self.P
        if P[K.P_KARNOPP] > 0.0:
            return karnopp_band_acceleration(v, f_app, P[K.P_M], P[K.P_BC], P[K.P_FC],
                                             P[K.P_FS], P[K.P_VS], self.STICK_BAND_M_S,
                                             self.STICK_TAU_S)
        f = friction_force(v, P[K.P_BC], P[K.P_FC], P[K.P_FS], P[K.P_VS], P[K.P_GAM])
        return (f_app - f) / P[K.P_M]

    def _common(self, t: float, y: np.ndarray):
        P, n = self.P, self.n
        pc = np.maximum(y[self.PC:self.PC + 2 * n].reshape(2, n), P[K.P_PMIN])
        xl, xh = self._openings(t, y)
        theta = P[K.P_THETA0] + P[K.P_OMEGA] * t + 2 * math.pi * np.arange(n) / n
        vd = self.chp[:, :, K.CH_VD]
        vol = 0.5 * vd * (1.0 - np.cos(theta)) + vd
        vdot = 0.5 * vd * P[K.P_OMEGA] * np.sin(theta)
        pm = np.array([y[K.PP], y[K.PR]])[:, None]
        return pc, xl, xh, vol, vdot, pm

    def _rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        """dy/dt at (t, y): the compiled :func:`_rhs_core`, the piston's friction law here
        (:meth:`_accel`)."""
        self.rhs_calls += 1
        o = self.params.oil
        out = np.empty_like(y)
        f_app = _rhs_core(t, y, out, self.P, self.chp, self.chi, self.s0, self.rate, self.t0,
                          self.tsv, self.ode, self.n, self.params.ddm.bulk_modulus_max_pa,
                          self.params.cylinder.bulk_modulus_max_pa, o.air_fraction,
                          o.air_reference_pressure_pa, o.air_polytropic_exponent)
        out[K.V] = self._accel(y[K.V], f_app)
        return out

    def _jac(self, t: float, y: np.ndarray) -> np.ndarray:
        """Analytic Jacobian of :meth:`_rhs` (the slow d(beta)/dp terms are left out; they
        only steer Radau's Newton iteration, not the accuracy of the solution)."""
        P, n = self.P, self.n
        o = self.params.oil
        patm = P[K.P_PATM]
        x, v = y[K.X], y[K.V]
        pc, xl, xh, vol, vdot, pm = self._common(t, y)
        dpl2 = P[K.P_DPL2]
        gh = orifice_dflow(xh / P[K.P_KF], pm - pc, dpl2)
        over = pc - pm - P[K.P_DPHOLD]
        gh = gh + np.where(self._held() & (over > 0.0), P[K.P_GBO], 0.0)
        gl = (orifice_dflow(xl / P[K.P_KFL], pc - P[K.P_PL], dpl2) + self.chp[:, :, K.CH_GLEAK]
              + np.where(pc > K.CHAMBER_RELIEF_PA, P[K.P_GREL], 0.0))
        # flow per unit opening, for the poppet states' columns
        fh = np.where(self.ode[..., 1], orifice_flow(1.0 / P[K.P_KF], pm - pc, dpl2), 0.0)
        fl = np.where(self.ode[..., 0], orifice_flow(1.0 / P[K.P_KFL], pc - P[K.P_PL], dpl2),
                      0.0)
        beta_c = bulk_modulus(pc + patm, self.params.ddm.bulk_modulus_max_pa, o.air_fraction,
                              o.air_reference_pressure_pa, o.air_polytropic_exponent)
        kc = beta_c / vol
        J = np.zeros((self.ny, self.ny))
        idx = self.PC + np.arange(2 * n)
        J[idx, idx] = -(kc * (gh + gl)).ravel()
        J[idx, self.YH + np.arange(2 * n)] = (kc * fh).ravel()
        J[idx, self.YL + np.arange(2 * n)] = -(kc * fl).ravel()
        q = self.Q
        J[K.X, K.V] = 1.0
        eps = 1e-6
        # d(dv/dt)/dv of the friction law in use, numerically (its force part aside)
        J[K.V, K.V] = (self._accel(v + eps, 0.0) - self._accel(v - eps, 0.0)) / (2 * eps)
        J[K.V, K.X] = -P[K.P_K] / P[K.P_M]
        if x < 0.0 or x > P[K.P_STROKE]:
            J[K.V, K.X] -= P[K.P_KSTOP] / P[K.P_M]
            J[K.V, K.V] -= P[K.P_CSTOP] / P[K.P_M]
        J[K.V, K.PP] = P[K.P_AP] / P[K.P_M]
        J[K.V, K.PR] = -P[K.P_AR] / P[K.P_M]
        bc = self.params.cylinder.bulk_modulus_max_pa
        for b, (man, vo, vacc, ppre, vman, apist) in enumerate((
                (K.PP, y[K.VOP], P[K.P_VAP], P[K.P_PAP0], P[K.P_VP0] + P[K.P_AP] * x,
                 -P[K.P_AP]),
                (K.PR, y[K.VOR], P[K.P_VAR], P[K.P_PAR0], P[K.P_VR0] - P[K.P_AR] * x,
                 P[K.P_AR]))):
            pacc = accumulator_pressure(vo, vacc, ppre, P[K.P_KAP], patm)
            pmb = max(y[man], P[K.P_PMIN])
            ga = orifice_dflow(P[K.P_KV], pmb - pacc, dpl2) if (vo > 0.0 or pmb > pacc) else 0.0
            km = bulk_modulus(pmb + patm, bc, o.air_fraction, o.air_reference_pressure_pa,
                              o.air_polytropic_exponent) / vman
            rows = self.PC + b * n + np.arange(n)
            J[rows, man] = kc[b] * gh[b]
            J[man, rows] = km * gh[b]
            grel = P[K.P_GREL] if pmb > P[K.P_PREL] else 0.0
            J[man, man] = -km * (gh[b].sum() + ga + grel)
            J[man, K.V] = km * apist
            J[man, self.YH + b * n + np.arange(n)] = -km * fh[b]
            J[K.VOP + b, man] = ga
            J[q + b, rows] = gh[b]
            J[q + b, man] = -gh[b].sum()
            J[q + b, self.YH + b * n + np.arange(n)] = -fh[b]
        # the poppet states
        al, ah = self._poppet_accel(pc, pm)
        for w, (yi, ui, a) in enumerate(((self.YL, self.UL, al), (self.YH, self.UH, ah))):
            u = y[ui:ui + 2 * n].reshape(2, n)
            live = self.ode[..., w]
            push = live & ((u > 0.0) | (a > 0.0))
            for b in range(2):
                for i in np.flatnonzero(live[b]):
                    r = b * n + i
                    J[yi + r, ui + r] = 1.0
                    if not push[b, i]:
                        continue
                    if w == 0:
                        J[ui + r, self.PC + r] = -P[K.P_LACC]
                    else:
                        J[ui + r, self.PC + r] = P[K.P_HACC]
                        J[ui + r, K.PP + b] = -P[K.P_HACC]
        # sparse: Radau factorises it with splu (the poppet states make it 10n + 9 wide,
        # each chamber coupled only to its manifold)
        return csc_matrix(J)

    # -- discrete part --------------------------------------------------------------------
    def _progress(self, t: float, y: np.ndarray) -> np.ndarray:
        """Travel progress [2, N, 2] of every valve, whichever way it moves."""
        s = self._s(t)
        n = self.n
        for w, yi in ((0, self.YL), (1, self.YH)):
            ys = y[yi:yi + 2 * n].reshape(2, n)
            for b, i in np.argwhere(self.ode[..., w]):
                s[b, i, w] = poppet_progress(float(np.clip(ys[b, i], 0.0, 1.0)))
        return s

    def _set_valve(self, t: float, y: np.ndarray, b: int, i: int, w: int, rate: int,
                   direction: int) -> None:
        """Put a valve on its time law from where it is now: ``rate`` -1 (closing), +1
        (opening at 1/t_s) or 0 (at rest); ``direction`` is its new LDIR/HDIR flag."""
        s = self._progress(t, y)
        self.s0[b, i, w] = s[b, i, w]
        # an active travel from its end waits for the chamber's delay first (progress
        # beyond that end, as in the kernel); one reversed mid-way has current already
        if direction in (K.CLOSING, K.REOPENING) and rate != 0:
            end = 1.0 if rate < 0 else 0.0
            if abs(s[b, i, w] - end) < 1e-9:   # at its end (a poppet state's round-off)
                self.s0[b, i, w] = end - rate * self.chp[b, i, K.CH_DELAY] / self.tsv[b, i, w]
        self.t0[b, i, w] = t
        self.rate[b, i, w] = rate
        self.ode[b, i, w] = False
        self.chi[b, i, K.LDIR if w == 0 else K.HDIR] = direction

    def _open_passively(self, t: float, y: np.ndarray, b: int, i: int, w: int) -> None:
        """A passive opening: the poppet's force balance (physical) or the time law."""
        if self.P[K.P_POPPET] > 0.0:
            self._set_valve(t, y, b, i, w, 0, K.OPENING)
            self.ode[b, i, w] = True
            r = b * self.n + i
            yi, ui = (self.YL, self.UL) if w == 0 else (self.YH, self.UH)
            y[yi + r] = poppet_position(self.s0[b, i, w])
            y[ui + r] = 0.0
        else:
            self._set_valve(t, y, b, i, w, 1, K.OPENING)

    def _angle_event(self, t: float, y: np.ndarray, i: int, kind: int) -> None:
        """The valve law at an angle event, the kernel's own (``kernel.angle_event``);
        a travel it starts begins at the event's exact time."""
        for b in range(2):
            start, _ = K.angle_event(self.chi, b, i, kind, self.P[K.P_POPPET] > 0.0)
            stuck_l, stuck_h = self.chp[b, i, K.CH_LSTUCK], self.chp[b, i, K.CH_HSTUCK]
            if start == K.START_LPV_CLOSE and stuck_l == 0.0:   # a stuck LPV stays open
                self._set_valve(t, y, b, i, 0, -1, K.CLOSING)
            elif start == K.START_HPV_CLOSE:
                self._set_valve(t, y, b, i, 1, -1, K.CLOSING)
            elif start == K.START_HPV_REOPEN and stuck_h == 0.0:   # a stuck HPV stays shut
                self._set_valve(t, y, b, i, 1, 1, K.REOPENING)

    def _margins(self, t: float, y: np.ndarray) -> np.ndarray:
        """Signed margins of every armed rule (a rule fires when > 0), R_* rows."""
        n, P, c = self.n, self.P, self.chi
        pc = y[self.PC:self.PC + 2 * n].reshape(2, n)
        pm = np.array([y[K.PP], y[K.PR]])[:, None]
        s = self._s(t)
        hclosed = c[:, :, K.HDIR] < 0
        g_hrel = np.where(hclosed & (c[:, :, K.HHOLD] == 1) & (s[:, :, 1] <= 0.0),
                          pm - pc, -np.inf)
        g_hopen = np.where(hclosed & (c[:, :, K.HHOLD] == 0) & (self.chp[:, :, K.CH_HSTUCK] == 0),
                           pc - pm - P[K.P_CRACK], -np.inf)
        g_lopen = np.where((c[:, :, K.LDIR] < 0) & (c[:, :, K.LHOLD] == 0),
                           P[K.P_PL] - P[K.P_LCRACK] - pc, -np.inf)
        g_lfull = np.where(self.ode[..., 0], y[self.YL:self.YL + 2 * n].reshape(2, n) - 1.0,
                           -np.inf)
        g_hfull = np.where(self.ode[..., 1], y[self.YH:self.YH + 2 * n].reshape(2, n) - 1.0,
                           -np.inf)
        return np.stack([g_hrel, g_hopen, g_lopen, g_lfull, g_hfull])

    def _apply_pressure_rules(self, t: float, y: np.ndarray) -> None:
        for _ in range(4 * self.n):
            g = self._margins(t, y)
            hit = np.argwhere(g >= 0.0)
            if hit.size == 0:
                return
            for rule, b, i in hit:
                self._fire(t, y, int(rule), int(b), int(i))

    def _fire(self, t: float, y: np.ndarray, rule: int, b: int, i: int) -> None:
        """Apply rule ``rule`` (R_*) to chamber i of bank b at time t."""
        if rule == R_HREL:
            self.chi[b, i, K.HHOLD] = 0
        elif rule == R_HOPEN:
            self._open_passively(t, y, b, i, 1)
            self.chi[b, i, K.LHOLD] = 0
        elif rule == R_LOPEN:
            self._open_passively(t, y, b, i, 0)
        else:  # a poppet at its full lift: at rest, open
            w = 0 if rule == R_LFULL else 1
            r = b * self.n + i
            yi, ui = (self.YL, self.UL) if w == 0 else (self.YH, self.UH)
            y[yi + r] = 1.0
            y[ui + r] = 0.0
            self._set_valve(t, y, b, i, w, 0, K.OPENING)

    def _next_valve_end(self, t: float) -> float:
        s = self._raw(t)
        # a travel's end, or the end of its delay (where the poppet starts to move: a kink)
        to_end = np.where(self.rate > 0, 1.0 - s, np.where(self.rate < 0, s, 0.0))
        to_move = np.where(self.rate > 0, -s, np.where(self.rate < 0, s - 1.0, 0.0))
        waiting = to_move * self.tsv >= 1e-12   # a delay within a picosecond is over
        remaining = np.where(waiting, to_move, to_end) * self.tsv
        # a travel within a picosecond of its end has ended: snap it, so that no segment
        # of zero length is ever asked for
        done = ~waiting & (remaining > 0.0) & (remaining < 1e-12)
        if done.any():
            end = np.where(self.rate > 0, 1.0, 0.0)
            self.s0 = np.where(done, end, self.s0)
            self.t0 = np.where(done, t, self.t0)
            self.rate = np.where(done, 0.0, self.rate)
            remaining = np.where(done, 0.0, remaining)
        moving = remaining > 0.0
        if not moving.any():
            return math.inf
        return t + float(remaining[moving].min())

    # -- run ----------------------------------------------------------------------------
    def run(self, duration_s: float, decide: Decide, progress: Any = None
            ) -> dict[str, float]:
        """Integrate ``duration_s`` seconds; ``decide(k)`` gives (u_piston, u_rod) for
        sample ``k`` like :meth:`Plant.apply_sample_decisions`, asked at sample ``k-1``.
        ``progress``: a bar (tqdm) advanced by the samples integrated. Returns totals."""
        P, n = self.P, self.n
        pl = self.plant
        pl.reset()
        self.chi = pl.chi  # the plant's own decision bookkeeping acts on this array
        self.chp = pl.chp  # each chamber's own parameters, the faults started on it
        self.tsv = np.stack([self.chp[:, :, K.CH_TSL], self.chp[:, :, K.CH_TSH]], axis=-1)
        self.s0 = pl.chf[:, :, K.LS:K.HS + 1].copy()
        self.rate = np.zeros((2, n, 2))   # at rest: LPVs open, HPVs closed
        self.ode = np.zeros((2, n, 2), dtype=bool)
        self.t0 = np.zeros((2, n, 2))
        y = np.concatenate([pl.mech, pl.chf[:, :, K.CP].ravel(), np.zeros(8 * n + 3)])
        omega, ts_sample = P[K.P_OMEGA], pl.sample_period_s
        # the schedule of angle events: (time, order, chamber, kind), from the kernel's
        # own offsets of one revolution, repeated
        sched = []
        for off, order, i, kd in K.event_offsets(P, n):
            q = 0
            while (te := (off + 2 * math.pi * q) / omega) <= duration_s:
                sched.append((te, order, i, kd))
                q += 1
        sched.sort()
        # at sample k the decisions for sample k+1 are set (the HIL timing: computed from
        # the measurements of sample k, latched just after the chambers reach sample k+1)
        samples = [(k * ts_sample, -1, k, -1) for k in range(int(duration_s / ts_sample) + 1)]
        events = sorted(sched + samples)
        t = 0.0
        ei = 0
        self.segments = 0
        h_last = 0.0
        while t < duration_s:
            # apply everything due now
            while ei < len(events) and events[ei][0] <= t + 1e-12:
                te, order, a, kd = events[ei]
                if order == -1:
                    # the chamber faults due by this sample start (the plant's schedule)
                    while pl._faults and pl._faults[0][0] * pl.dt <= t + 1e-12:
                        _, fb, fi, kind, value = pl._faults.pop(0)
                        pl._start_fault(fb, fi, kind, value)
                        self.tsv = np.stack([self.chp[:, :, K.CH_TSL],
                                             self.chp[:, :, K.CH_TSH]], axis=-1)
                    up, ur = decide(a + 1)
                    pl.apply_sample_decisions(a + 1, up, ur)
                    if progress is not None and a:
                        progress.update(1)
                else:
                    self._angle_event(t, y, a, kd)
                ei += 1
            self._apply_pressure_rules(t, y)
            t_next = min(events[ei][0] if ei < len(events) else duration_s,
                         self._next_valve_end(t), duration_s)
            if t_next <= t:
                t_next = min(t + 1e-9, duration_s)

            def ev(tt: float, yy: np.ndarray) -> float:
                return float(self._margins(tt, yy).max())

            ev.terminal = True  # type: ignore[attr-defined]
            ev.direction = 1.0  # type: ignore[attr-defined]
            g0 = ev(t, y)
            # a segment starts with the step the last one had reached (the step before
            # its last, which the segment's end cut short; of a segment of two steps, its
            # last): Radau's own first step, chosen from nothing, is far shorter and costs
            # two evaluations more
            first = min(h_last, t_next - t) if h_last else None
            sol = solve_ivp(self._rhs, (t, t_next), y, method="Radau", rtol=self.rtol,
                            atol=self.atol, jac=self._jac, events=ev if g0 > -np.inf else None,
                            first_step=first)
            if sol.t.size >= 3:
                h_last = float(sol.t[-2] - sol.t[-3]) if sol.t.size > 3 else float(
                    sol.t[-1] - sol.t[-2])
            self.segments += 1
            if sol.status == -1:
                raise RuntimeError(f"reference solver failed at t={t}: {sol.message}")
            if sol.status == 1 and sol.t_events[0].size:
                t = float(sol.t_events[0][0])
                y = sol.y_events[0][0].copy()
                # the root is located to the solver's tolerance: fire the rule whose margin
                # crossed (the largest), and any other within a mPa of its own root
                g = self._margins(t, y)
                fire = {tuple(np.unravel_index(int(np.argmax(g)), g.shape))}
                fire |= {tuple(ix) for ix in np.argwhere(g >= -1e-3)}
                for rule, b, i in sorted(fire):
                    self._fire(t, y, int(rule), int(b), int(i))
            else:
                t = t_next
                y = sol.y[:, -1].copy()
        self.y = y
        q = self.Q
        return {"volume_piston_bank_m3": float(y[q + Q_VOL_P]),
                "volume_rod_bank_m3": float(y[q + Q_VOL_R]),
                "shaft_energy_j": float(y[q + Q_SHAFT]),
                "position_m": float(y[K.X]),
                "pressure_piston_pa": float(y[K.PP]),
                "pressure_rod_pa": float(y[K.PR])}
