"""Reference solution of the same drive equations with scipy's stiff solver.

Independent of the fixed-step kernel in everything but the elemental laws
(:mod:`ddhcd_rt.core.physics`): the continuous states are integrated by
``scipy.integrate.solve_ivp`` (Radau, tight tolerances) with the exact bulk-modulus law
(no table); the valve logic is event driven: angle events (closing starts, decision
latches) split the integration at their exact times, passive openings and hold releases
are located by the solver's root finding, and poppet travel ends are kinks that also
split it. Slow (pure numpy), so it serves tests and the benchmark over short runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.physics import (
    accumulator_pressure,
    bulk_modulus,
    end_stop_force,
    friction_force,
    orifice_dflow,
    orifice_flow,
    poppet_position,
    slip_friction,
)
from plant_emulator import kernel as K
from plant_emulator.model import Plant, pack_params

# extra quadrature states after the 6 mechanical and 2N chamber pressures
Q_VOL_P, Q_VOL_R, Q_SHAFT = range(3)

Decide = Callable[[int], tuple[int, int]]


class ReferenceSolver:
    """Event-driven stiff integration of the drive; same inputs and outputs as Plant."""

    def __init__(self, params: Params, rtol: float = 1e-7, atol_pa: float = 1.0) -> None:
        self.params = params
        self.plant = Plant(params)  # only for the initial state and slot arithmetic
        self.n = params.ddm.chambers_per_bank
        self.P = pack_params(params)
        self.rtol = rtol
        n = self.n
        self.ny = 6 + 2 * n + 3
        atol = np.full(self.ny, atol_pa)
        atol[K.X] = 1e-10
        atol[K.V] = 1e-9
        atol[K.VOP] = atol[K.VOR] = 1e-13
        atol[6 + 2 * n:] = [1e-13, 1e-13, 1e-6]
        self.atol = atol
        self.rhs_calls = 0

    # -- continuous part ------------------------------------------------------------------
    def _valves(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(self.s0 + self.dir * (t - self.t0) / self.P[K.P_TS], 0.0, 1.0)
        x = poppet_position(s)
        return x[..., 0], x[..., 1]  # LPV, HPV openings [2, N]

    #: Karnopp's stick band for the continuous solver (m/s): inside it, a piston whose
    #: other forces stay below the break-away force is pulled to rest within STICK_TAU_S
    STICK_BAND_M_S = 1e-4
    STICK_TAU_S = 1e-3

    def _accel(self, v: float, f_app: float) -> float:
        """dv/dt (m/s^2) under the forces ``f_app`` (N) and friction: Eq. 2 (tanh), or the
        Karnopp model with its stick band (the kernel decides the stick per step,
        ``physics.karnopp_step``; the two agree on slip, and both hold a stuck piston)."""
        P = self.P
        if P[K.P_KARNOPP] > 0.0:
            if abs(v) < self.STICK_BAND_M_S:
                if abs(f_app) <= P[K.P_FS]:
                    return -v / self.STICK_TAU_S
                return (f_app - math.copysign(P[K.P_FS], f_app)) / P[K.P_M]
            f = slip_friction(v, P[K.P_BC], P[K.P_FC], P[K.P_FS], P[K.P_VS])
        else:
            f = friction_force(v, P[K.P_BC], P[K.P_FC], P[K.P_FS], P[K.P_VS], P[K.P_GAM])
        return (f_app - f) / P[K.P_M]

    def _rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        self.rhs_calls += 1
        P, n = self.P, self.n
        o = self.params.oil
        patm = P[K.P_PATM]
        x, v, pp, pr, vop, vor = y[:6]
        # trial points of the solver may dip below the cavitation floor; the laws see it
        pc = np.maximum(y[6:6 + 2 * n].reshape(2, n), P[K.P_PMIN])
        xl, xh = self._valves(t)
        theta = P[K.P_THETA0] + P[K.P_OMEGA] * t + 2 * math.pi * np.arange(n) / n
        vd = np.array([P[K.P_VDP], P[K.P_VDR]])[:, None]
        vol = 0.5 * vd * (1.0 - np.cos(theta)) + vd
        vdot = 0.5 * vd * P[K.P_OMEGA] * np.sin(theta)
        pm = np.array([pp, pr])[:, None]
        dpl2 = P[K.P_DPL2]
        qh = orifice_flow(xh / P[K.P_KF], pm - pc, dpl2)
        ql = orifice_flow(xl / P[K.P_KFL], pc - P[K.P_PL], dpl2)
        beta_c = bulk_modulus(pc + patm, self.params.ddm.bulk_modulus_max_pa, o.air_fraction,
                              o.air_reference_pressure_pa, o.air_polytropic_exponent)
        dpc = beta_c / vol * (qh - ql - vdot)
        # a cavitating chamber holds the vapour pressure: it cannot fall below it (the
        # kernel clamps its state the same way)
        dpc = np.where((y[6:6 + 2 * n].reshape(2, n) <= P[K.P_PMIN]) & (dpc < 0.0), 0.0, dpc)
        f_p = pp * P[K.P_AP] - pr * P[K.P_AR]
        f_app = (f_p - P[K.P_K] * x
                 + end_stop_force(x, v, P[K.P_STROKE], P[K.P_KSTOP], P[K.P_CSTOP]))
        out = np.empty_like(y)
        out[K.X] = v
        out[K.V] = self._accel(v, f_app)
        qbank = -qh.sum(axis=1)
        bc = self.params.cylinder.bulk_modulus_max_pa
        for b, (man, vo, vacc, ppre, vman, qpist) in enumerate((
                (K.PP, vop, P[K.P_VAP], P[K.P_PAP0], P[K.P_VP0] + P[K.P_AP] * x, -P[K.P_AP] * v),
                (K.PR, vor, P[K.P_VAR], P[K.P_PAR0], P[K.P_VR0] - P[K.P_AR] * x, P[K.P_AR] * v))):
            pacc = accumulator_pressure(vo, vacc, ppre, P[K.P_KAP], patm)
            pmb = max(y[man], P[K.P_PMIN])
            qa = orifice_flow(P[K.P_KV], pmb - pacc, dpl2) if (vo > 0.0 or pmb > pacc) else 0.0
            beta_m = bulk_modulus(pmb + patm, bc, o.air_fraction, o.air_reference_pressure_pa,
                                  o.air_polytropic_exponent)
            qrel = max(pmb - P[K.P_PREL], 0.0) * P[K.P_GREL]
            out[man] = beta_m / vman * (qbank[b] - qa - qrel + qpist)
            out[K.VOP + b] = qa
        out[6:6 + 2 * n] = dpc.ravel()
        q = 6 + 2 * n
        out[q + Q_VOL_P] = qbank[0]
        out[q + Q_VOL_R] = qbank[1]
        out[q + Q_SHAFT] = -(pc * vdot).sum()
        return out

    def _jac(self, t: float, y: np.ndarray) -> np.ndarray:
        """Analytic Jacobian of :meth:`_rhs` (the slow d(beta)/dp terms are left out; they
        only steer Radau's Newton iteration, not the accuracy of the solution)."""
        P, n = self.P, self.n
        o = self.params.oil
        patm = P[K.P_PATM]
        x, v = y[K.X], y[K.V]
        pc = np.maximum(y[6:6 + 2 * n].reshape(2, n), P[K.P_PMIN])
        xl, xh = self._valves(t)
        theta = P[K.P_THETA0] + P[K.P_OMEGA] * t + 2 * math.pi * np.arange(n) / n
        vd = np.array([P[K.P_VDP], P[K.P_VDR]])[:, None]
        vol = 0.5 * vd * (1.0 - np.cos(theta)) + vd
        pm = np.array([y[K.PP], y[K.PR]])[:, None]
        dpl2 = P[K.P_DPL2]
        gh = orifice_dflow(xh / P[K.P_KF], pm - pc, dpl2)
        gl = orifice_dflow(xl / P[K.P_KFL], pc - P[K.P_PL], dpl2)
        beta_c = bulk_modulus(pc + patm, self.params.ddm.bulk_modulus_max_pa, o.air_fraction,
                              o.air_reference_pressure_pa, o.air_polytropic_exponent)
        kc = beta_c / vol
        J = np.zeros((self.ny, self.ny))
        idx = 6 + np.arange(2 * n)
        J[idx, idx] = -(kc * (gh + gl)).ravel()
        q = 6 + 2 * n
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
            rows = 6 + b * n + np.arange(n)
            J[rows, man] = kc[b] * gh[b]
            J[man, rows] = km * gh[b]
            grel = P[K.P_GREL] if pmb > P[K.P_PREL] else 0.0
            J[man, man] = -km * (gh[b].sum() + ga + grel)
            J[man, K.V] = km * apist
            J[K.VOP + b, man] = ga
            J[q + b, rows] = gh[b]
            J[q + b, man] = -gh[b].sum()
        return J

    # -- discrete part --------------------------------------------------------------------
    def _s(self, t: float) -> np.ndarray:
        return np.clip(self.s0 + self.dir * (t - self.t0) / self.P[K.P_TS], 0.0, 1.0)

    def _set_valve(self, t: float, b: int, i: int, w: int, direction: int) -> None:
        s = self._s(t)
        self.s0[b, i, w] = s[b, i, w]
        self.t0[b, i, w] = t
        self.dir[b, i, w] = direction
        self.chi[b, i, K.LDIR if w == 0 else K.HDIR] = direction

    def _angle_event(self, t: float, i: int, kind: int) -> None:
        """The valve law at an angle event, the kernel's own (``kernel.angle_event``);
        a closing it starts begins at the event's exact time."""
        for b in range(2):
            start, _ = K.angle_event(self.chi, b, i, kind)
            if start == K.START_LPV_CLOSE:
                self._set_valve(t, b, i, 0, -1)
            elif start == K.START_HPV_CLOSE:
                self._set_valve(t, b, i, 1, -1)

    def _margins(self, t: float, y: np.ndarray) -> np.ndarray:
        """Signed margins of every armed pressure rule (a rule fires when > 0)."""
        n, P, c = self.n, self.P, self.chi
        pc = y[6:6 + 2 * n].reshape(2, n)
        pm = np.array([y[K.PP], y[K.PR]])[:, None]
        s = self._s(t)
        hclosed = c[:, :, K.HDIR] < 0
        g_hrel = np.where(hclosed & (c[:, :, K.HHOLD] == 1) & (s[:, :, 1] <= 0.0),
                          pm - pc, -np.inf)
        g_hopen = np.where(hclosed & (c[:, :, K.HHOLD] == 0), pc - pm - P[K.P_CRACK], -np.inf)
        g_lopen = np.where((c[:, :, K.LDIR] < 0) & (c[:, :, K.LHOLD] == 0),
                           P[K.P_PL] - P[K.P_CRACK] - pc, -np.inf)
        return np.stack([g_hrel, g_hopen, g_lopen])

    def _apply_pressure_rules(self, t: float, y: np.ndarray) -> None:
        for _ in range(4 * self.n):
            g = self._margins(t, y)
            hit = np.argwhere(g >= 0.0)
            if hit.size == 0:
                return
            for rule, b, i in hit:
                self._fire(t, int(rule), int(b), int(i))

    def _fire(self, t: float, rule: int, b: int, i: int) -> None:
        """Apply pressure rule ``rule`` (0: HPV hold release, 1: HPV passive opening,
        2: LPV passive opening) to chamber i of bank b at time t."""
        if rule == 0:
            self.chi[b, i, K.HHOLD] = 0
        elif rule == 1:
            self._set_valve(t, b, i, 1, +1)
            self.chi[b, i, K.LHOLD] = 0
        else:
            self._set_valve(t, b, i, 0, +1)

    def _next_valve_end(self, t: float) -> float:
        ts = self.P[K.P_TS]
        s = self._s(t)
        remaining = np.where(self.dir > 0, 1.0 - s, s) * ts
        # a travel within a picosecond of its end has ended: snap it, so that no segment
        # of zero length is ever asked for
        done = (remaining > 0.0) & (remaining < 1e-12)
        if done.any():
            end = np.where(self.dir > 0, 1.0, 0.0)
            self.s0 = np.where(done, end, self.s0)
            self.t0 = np.where(done, t, self.t0)
            remaining = np.where(done, 0.0, remaining)
        moving = remaining > 0.0
        if not moving.any():
            return math.inf
        return t + float(remaining[moving].min())

    # -- run ----------------------------------------------------------------------------
    def run(self, duration_s: float, decide: Decide) -> dict[str, float]:
        """Integrate ``duration_s`` seconds; ``decide(k)`` gives (u_piston, u_rod) for
        sample ``k`` like :meth:`Plant.apply_sample_decisions`, asked at sample ``k-1``.
        Returns totals."""
        P, n = self.P, self.n
        pl = self.plant
        pl.reset()
        self.chi = pl.chi  # the plant's own decision bookkeeping acts on this array
        self.s0 = pl.chf[:, :, 1:3].copy()
        self.dir = np.stack([pl.chi[:, :, K.LDIR], pl.chi[:, :, K.HDIR]], axis=-1).astype(float)
        self.t0 = np.zeros((2, n, 2))
        y = np.concatenate([pl.mech, pl.chf[:, :, K.CP].ravel(), np.zeros(3)])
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
        while t < duration_s:
            # apply everything due now
            while ei < len(events) and events[ei][0] <= t + 1e-12:
                te, order, a, kd = events[ei]
                if order == -1:
                    up, ur = decide(a + 1)
                    pl.apply_sample_decisions(a + 1, up, ur)
                else:
                    self._angle_event(t, a, kd)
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
            sol = solve_ivp(self._rhs, (t, t_next), y, method="Radau", rtol=self.rtol,
                            atol=self.atol, jac=self._jac, events=ev if g0 > -np.inf else None)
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
                    self._fire(t, int(rule), int(b), int(i))
            else:
                t = t_next
                y = sol.y[:, -1].copy()
        self.y = y
        q = 6 + 2 * n
        return {"volume_piston_bank_m3": float(y[q + Q_VOL_P]),
                "volume_rod_bank_m3": float(y[q + Q_VOL_R]),
                "shaft_energy_j": float(y[q + Q_SHAFT]),
                "position_m": float(y[K.X]),
                "pressure_piston_pa": float(y[K.PP]),
                "pressure_rod_pa": float(y[K.PR])}
