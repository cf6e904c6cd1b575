"""The fixed-step integrator of the full drive (numba, cached).

One call, :func:`advance`, integrates ``n_steps`` steps of ``dt`` seconds. Per step:

1. angle events (valve closing starts, decision latches) inside the step, with the exact
   fraction of the step at which the shaft crosses the angle;
2. poppet travel (constant acceleration over ``t_s``);
3. mechanics, symplectic Euler (velocity first, then position);
4. pressures, backward Euler: each bank's chambers and its cylinder chamber form a star
   (every chamber couples only to its manifold), solved by Newton with the chambers
   eliminated analytically, so one iteration costs O(N_c) (docs/model.md, "Integration");
5. accumulator oil, passive valve openings and hold releases, energy accounting.

The state lives in arrays owned by :class:`plant_emulator.model.Plant`; this module only
knows their layout (the index constants below).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ddhcd_rt.core import physics

_jit = nb.njit(cache=True, fastmath=True, nogil=True)

orifice_flow = _jit(physics.orifice_flow)


@_jit
def _orifice(g: float, dp: float, dp_lam2: float) -> tuple[float, float]:
    """(flow, d flow / d dp) of :func:`physics.orifice_flow` with one pair of square roots
    (the same formulas as physics.orifice_flow / orifice_dflow, checked by a test)."""
    r = math.sqrt(math.sqrt(dp * dp + dp_lam2))
    return g * dp / r, g * (0.5 * dp * dp + dp_lam2) / (r * r * r * r * r)
friction_force = _jit(physics.friction_force)
karnopp_step = _jit(physics.karnopp_step)
end_stop_force = _jit(physics.end_stop_force)
accumulator_pressure = _jit(physics.accumulator_pressure)
poppet_position = _jit(physics.poppet_position)
poppet_progress = _jit(physics.poppet_progress)
poppet_opening_acceleration = _jit(physics.poppet_opening_acceleration)

# --- mechanical / cylinder state: float64[6]; pressures are gauge (Pa), as in the paper
X, V, PP, PR, VOP, VOR = range(6)

# --- chamber float state: float64[2, N, N_CHF]
# pressure (Pa), LPV and HPV travel progress (0 closed .. 1 open), and the opening speed
# of a poppet pushed open by its force balance (lift fractions per s)
CP, LS, HS, LU, HU = range(5)
N_CHF = 5

# --- chamber int state: int8[2, N, N_INT]
LDIR, HDIR, LHOLD, HHOLD, PARM, PACT, MACT, PPEND, MPEND = range(9)
N_INT = 9

# --- per-chamber parameters: float64[2, N, N_CHP]. A rig's chambers are not identical
# (a specimen's spread), and a chamber can fail (a fault injected at a time); the design
# values are the defaults (Plant.reset_chambers). Physics, not flags: the controller never
# reads them.
(
    CH_VD,       # displacement (m^3)
    CH_GLEAK,    # leakage conductance chamber -> low pressure, laminar (m^3/s/Pa)
    CH_TSL,      # LPV active travel time (s)
    CH_TSH,      # HPV active travel time (s)
    CH_DELAY,    # delay of an active travel after its command (s): the coil's current rise
    CH_ACC,      # scale of the passive openings' acceleration (1: the design poppet)
    CH_LSTUCK,   # 1: the LPV is stuck open (it closes no more: the chamber cannot pressurise)
    CH_HSTUCK,   # 1: the HPV is stuck closed (it opens no more: no delivery)
) = range(8)
N_CHP = 8
#: a chamber pressurised against a shut HPV (a stuck valve) is relieved to low pressure
#: above this gauge pressure, through the relief conductance: a bound of the emulator, where
#: a real chamber would be damaged (docs/model.md, "Chamber faults")
CHAMBER_RELIEF_PA = 400e5

# --- packed parameters: float64[N_PAR]
(
    P_M, P_K, P_AP, P_AR, P_BC, P_FC, P_FS, P_VS, P_GAM, P_VP0, P_VR0, P_STROKE, P_KSTOP,
    P_CSTOP, P_VAP, P_VAR, P_KAP, P_PAP0, P_PAR0, P_KV, P_PATM, P_OMEGA, P_VDP, P_VDR,
    P_KF, P_TS, P_PL, P_CRACK, P_DPL2, P_PMIN, P_A_LATCH_M, P_A_LATCH_P, P_A_LP, P_A_HP,
    P_A_HM, P_THETA0, P_KFL, P_PREL, P_GREL, P_KARNOPP, P_POPPET, P_HACC, P_LACC, P_LSPR,
    P_LCRACK, P_DPHOLD, P_GBO, P_FLOAD,
) = range(48)
N_PAR = 48

# --- accumulators (integrated quantities): float64[N_ACC]
(
    A_VOL_P, A_VOL_R,          # oil delivered by the piston / rod bank into the cylinder side (m^3)
    A_SHAFT,                   # shaft work into the fluid (J)
    A_HYD_P, A_HYD_R,          # hydraulic work of the banks into the cylinder lines (J)
    A_VALVE,                   # dissipation in the DDM valves (J)
    A_FRIC,                    # friction dissipation (J)
    A_PISTON,                  # work of the pressures on the piston (J)
    A_ACCL,                    # dissipation in the accumulator lines (J)
    A_STROKES_P, A_STROKES_M,  # strokes started (pump, motor), both banks
    A_LATCHES,                 # decision latches
    A_RELIEF,                  # oil through the relief valves (m^3)
    A_LP,                      # work given to the low-pressure supply, int p_L Q_LP (J)
    A_OIL_CH,                  # compression work held in the chambers' oil (J)
    A_OIL_CYL,                 # compression work held in the cylinder sides' oil (J)
    A_GAS,                     # work stored in the accumulators' gas, int p_A Q_A (J)
    A_RELIEF_J,                # dissipation in the relief valves (J)
    A_STOP,                    # work absorbed by the end stops (J)
    A_OVER,                    # highest chamber pressure above its HP manifold (Pa)
    A_VALVE_IDLE,              # the part of A_VALVE in chambers idling (HPV shut, no stroke)
) = range(21)
N_ACC = 21

# --- trace of one chamber per step: float64[n, N_TR]
TR_T, TR_ANGLE, TR_P, TR_XL, TR_XH, TR_QH, TR_QL, TR_PMAN = range(8)
N_TR = 8

TWO_PI = 2.0 * math.pi
NEWTON_TOL_PA = 50.0  # pressure correction (Pa) below which a Newton solve has converged


@_jit
def _inv_beta(p: float, tab: np.ndarray, u0: float, du: float) -> float:
    """1/beta (1/Pa) by linear interpolation in sqrt(p) of a precomputed table."""
    u = (math.sqrt(p) - u0) / du
    if u <= 0.0:
        return tab[0]
    n = tab.shape[0] - 1
    if u >= n:
        return tab[n]
    i = int(u)
    f = u - i
    return tab[i] * (1.0 - f) + tab[i + 1] * f


@_jit
def _hpv(g: float, held: bool, dp: float, dp_lam2: float, dp_hold: float, g_bo: float
         ) -> tuple[float, float]:
    """(flow into the chamber, its slope in dp = p_manifold - p_chamber) through an HPV of
    conductance ``g``: the orifice, and for a valve the solenoid holds shut the blow-off
    above the holding pressure (the poppet lifts as far as the flow needs; linear, stiff)."""
    q = 0.0
    dq = 0.0
    if g > 0.0:
        q, dq = _orifice(g, dp, dp_lam2)
    if held and -dp > dp_hold:
        q -= g_bo * (-dp - dp_hold)
        dq += g_bo
    return q, dq


# a poppet's direction (LDIR/HDIR): closing (actively, t_s), opening (passively: the force
# balance, or t_s in the paper model) or open, and opening actively (t_s; an HPV whose
# motoring closure is reversed for a pumping stroke)
CLOSING, OPENING, REOPENING = -1, 1, 2


@_jit
def _start(chf, chi, chp, b, i, which, direction, frac, dt):
    """Start an active poppet travel (CLOSING or REOPENING, the chamber's own travel time)
    of valve ``which`` (LS/HS) at step fraction ``frac``. A delay (CH_DELAY) is travel
    progress beyond the end the poppet leaves from: progress outside [0, 1] is the poppet
    still at its end (``_opening``), so the movement begins that much later."""
    d = LDIR if which == LS else HDIR
    chi[b, i, d] = direction
    chf[b, i, LU if which == LS else HU] = 0.0
    ts = chp[b, i, CH_TSL] if which == LS else chp[b, i, CH_TSH]
    sgn = 1.0 if direction > 0 else -1.0
    # a travel from its end waits for the delay; one reversed mid-way has current already
    if (sgn < 0.0 and chf[b, i, which] >= 1.0) or (sgn > 0.0 and chf[b, i, which] <= 0.0):
        chf[b, i, which] = (1.0 if sgn < 0.0 else 0.0) - sgn * chp[b, i, CH_DELAY] / ts
    # pre-compensate the part of the step before the event; the regular update adds a full step
    chf[b, i, which] -= sgn * frac * dt / ts


@_jit
def _opening(s: float) -> float:
    """Normalised opening of a poppet at travel progress ``s``; progress outside [0, 1]
    (a delayed start) is the poppet at its end."""
    return poppet_position(min(1.0, max(0.0, s)))


# What starts at an angle event (the return value of ``angle_event``)
START_NONE, START_LPV_CLOSE, START_HPV_CLOSE, START_HPV_REOPEN = 0, 1, 2, 3
STROKE_NONE, STROKE_PUMP, STROKE_MOTOR = 0, 1, 2


def angle_event(chi, b, i, kind, physical):
    """The valve law at an angle event: chamber i of bank b reaches the angle of event
    ``kind`` (one of the P_A_* indices). Updates the chamber's flags in ``chi`` and returns
    (what valve travel starts, what stroke begins): START_* and STROKE_*.

    One source for both integrators: the fixed-step kernel compiles it with numba, the
    stiff reference calls it as it is; the caller starts the travel (a closing, or the
    reopening of an HPV), at its own notion of the event's time. The law (docs/model.md,
    "The valve logic"): a decision latched at its slot arms a stroke; closings start a
    valve time before their closed-by angles; pump -> motor keeps the HPV open, motor ->
    pump keeps the LPV closed, and with the ``physical`` valves also keeps the HPV open
    (its motoring closure, begun 5.5 deg before the pump latch, is reversed: no
    over-expansion and recompression); a slot without a decision releases a stale LPV hold
    (an idle chamber never stays sealed)."""
    start = START_NONE
    stroke = STROKE_NONE
    if kind == P_A_LATCH_M:  # motor latch, also the start of the motoring LPV closure
        arm = chi[b, i, MPEND]
        chi[b, i, MPEND] = 0
        if not arm and not chi[b, i, PACT]:
            chi[b, i, LHOLD] = 0  # no stale hold may seal an idle chamber
        if arm:
            chi[b, i, MACT] = 1
            stroke = STROKE_MOTOR
            if chi[b, i, LDIR] > 0:
                start = START_LPV_CLOSE
            chi[b, i, LHOLD] = 1
    elif kind == P_A_LATCH_P:  # pump latch (the chamber opposite the motor slot)
        arm = chi[b, i, PPEND]
        chi[b, i, PPEND] = 0
        chi[b, i, PARM] = arm
        if not arm and not chi[b, i, MACT]:
            chi[b, i, LHOLD] = 0
        if arm and chi[b, i, LDIR] < 0:
            # motor -> pump: keep the LPV closed through BDC (paper Sec. 2.1)
            chi[b, i, LHOLD] = 1
            if physical and chi[b, i, HDIR] < 0 and chi[b, i, HHOLD]:
                # ... and the HPV open: its motoring closure is under way, not seated
                chi[b, i, HHOLD] = 0
                start = START_HPV_REOPEN
    elif kind == P_A_LP and chi[b, i, PARM]:  # pumping LPV closure
        chi[b, i, PARM] = 0
        chi[b, i, PACT] = 1
        stroke = STROKE_PUMP
        if chi[b, i, LDIR] > 0:
            start = START_LPV_CLOSE
        chi[b, i, LHOLD] = 1
    elif kind == P_A_HP and chi[b, i, PACT]:  # pumping HPV closure, unless a motor stroke follows
        chi[b, i, PACT] = 0
        if not chi[b, i, MACT]:
            # the LPV may open once the chamber has decompressed (its hold is released by
            # a passive HPV opening; a reopened HPV, or a stroke that never reached the
            # manifold, leaves it set)
            chi[b, i, LHOLD] = 0
            if chi[b, i, HDIR] > 0:
                start = START_HPV_CLOSE
                chi[b, i, HHOLD] = 1
    elif kind == P_A_HM and chi[b, i, MACT]:  # motoring HPV closure
        chi[b, i, MACT] = 0
        if chi[b, i, HDIR] > 0:
            start = START_HPV_CLOSE
        chi[b, i, HHOLD] = 1
    return start, stroke


_angle_event = _jit(angle_event)


@_jit
def _event(chf, chi, chp, acc, b, i, kind, f, dt, physical):
    """Apply angle event ``kind`` to chamber i of bank b at fraction f of the step."""
    if kind == P_A_LATCH_M or kind == P_A_LATCH_P:  # noqa: SIM109 (numba: no tuple in)
        acc[A_LATCHES] += 0.5  # one latch per slot: pump + motor = 1 decision
    start, stroke = _angle_event(chi, b, i, kind, physical)
    if stroke == STROKE_MOTOR:
        acc[A_STROKES_M] += 1.0
    elif stroke == STROKE_PUMP:
        acc[A_STROKES_P] += 1.0
    # a stuck LPV stays open; a stuck HPV goes on closing
    if start == START_LPV_CLOSE and chp[b, i, CH_LSTUCK] == 0.0:
        _start(chf, chi, chp, b, i, LS, -1, f, dt)
    elif start == START_HPV_CLOSE:
        _start(chf, chi, chp, b, i, HS, -1, f, dt)
    elif start == START_HPV_REOPEN and chp[b, i, CH_HSTUCK] == 0.0:
        _start(chf, chi, chp, b, i, HS, REOPENING, f, dt)


EVENT_KINDS = (P_A_LATCH_M, P_A_LATCH_P, P_A_LP, P_A_HP, P_A_HM)
LATCH_KINDS = (P_A_LATCH_M, P_A_LATCH_P)
# Decision latches sit this far after their sample instant: a decision for sample k is
# consumed in the interval [k, k+1], so it must be set before the plant advances from k.
LATCH_EPS_RAD = 1e-9


def event_offsets(P: np.ndarray, n: int) -> list[tuple[float, int, int, int]]:
    """Every angle event of one revolution as (shaft angle after theta0 of its first
    occurrence, in (0, 2 pi]; order of its kind; chamber; kind), sorted: one source for
    both integrators' event schedules. Chamber i meets local angle e when the shaft is at
    e - 2 pi i / n; an event exactly at theta0 has passed (it belongs to the revolution
    before t = 0), except the decision latches, which sit LATCH_EPS_RAD after their sample
    instant."""
    rows = []
    th0 = P[P_THETA0]
    for order, kind in enumerate(EVENT_KINDS):
        for i in range(n):
            off = (P[kind] - TWO_PI * i / n - th0) % TWO_PI
            if kind in LATCH_KINDS:
                if off > TWO_PI - 1e-9:
                    off -= TWO_PI
                off += LATCH_EPS_RAD  # after its sample instant, never on the boundary
            elif off < 1e-12:
                off = TWO_PI
            rows.append((off, order, i, kind))
    rows.sort()
    return rows


def event_schedule(P: np.ndarray, n: int) -> np.ndarray:
    """The kernel's schedule: float64[5n, 3] rows (shaft angle, chamber, kind)."""
    th0 = P[P_THETA0]
    return np.array([(th0 + off, i, kind) for off, _, i, kind in event_offsets(P, n)],
                    dtype=np.float64)


@_jit
def _angle_events(chf, chi, chp, acc, P, sched, ptr, theta_prev, theta, dt):
    """Apply every scheduled event at a shaft angle in (theta_prev, theta]. ``ptr``
    (int64[2]) holds the next row of ``sched`` and the revolutions done. Step angles come
    from the integer step index, so one step's end is bitwise the next one's start and
    every event falls in exactly one step."""
    m = sched.shape[0]
    while True:
        row = ptr[0]
        at = sched[row, 0] + TWO_PI * ptr[1]
        if at > theta:
            return
        f = min(1.0, max(0.0, (at - theta_prev) / (theta - theta_prev)))
        i = int(sched[row, 1])
        kind = int(sched[row, 2])
        for b in range(2):
            _event(chf, chi, chp, acc, b, i, kind, f, dt, P[P_POPPET] > 0.0)
        ptr[0] = row + 1
        if ptr[0] == m:
            ptr[0] = 0
            ptr[1] += 1


@_jit
def advance(mech, chf, chi, chp, acc, P, sched, ptr, beta_ch, beta_cyl, tab_u0, tab_du,
            step0, n_steps, dt, trace, trace_bank, trace_chamber):
    """Integrate ``n_steps`` steps of ``dt`` (s) from global step index ``step0``.
    ``chp`` holds each chamber's own parameters (CH_*).

    Arrays are updated in place. ``trace`` (float64[n_steps, N_TR] or empty) receives one
    chamber's pressure, valve openings and flows per step. Returns the new step index.
    """
    n = chf.shape[1]
    omega = P[P_OMEGA]
    dtheta = omega * dt
    poppet = P[P_POPPET] > 0.0   # passive openings by the poppets' force balance
    hacc = P[P_HACC]
    lacc = P[P_LACC]
    lspr = P[P_LSPR]
    lcrack = P[P_LCRACK]
    dphold = P[P_DPHOLD]
    gbo = P[P_GBO]
    kf = P[P_KF]
    dpl2 = P[P_DPL2]
    pl = P[P_PL]
    pmin = P[P_PMIN]
    crack = P[P_CRACK]
    patm = P[P_PATM]
    kfl = P[P_KFL]
    prel_ch = CHAMBER_RELIEF_PA
    grel = P[P_GREL]
    # scratch per bank
    cap = np.empty(n)
    vdot = np.empty(n)
    p_old = np.empty(n)
    gh = np.empty(n)
    gl = np.empty(n)
    held = np.zeros(n, dtype=np.bool_)
    qh_i = np.empty(n)
    ql_i = np.empty(n)
    rr = np.empty(n)
    ss = np.empty(n)
    cos_off = np.empty(n)
    sin_off = np.empty(n)
    for i in range(n):
        cos_off[i] = math.cos(TWO_PI * i / n)
        sin_off[i] = math.sin(TWO_PI * i / n)
    # each valve's travel per step at its chamber's own travel time (chp is constant over
    # a call: a fault starts between calls, Plant.advance_steps), divided once here
    ds_valve = np.empty((2, n, 2))
    for b in range(2):
        for i in range(n):
            ds_valve[b, i, 0] = dt / chp[b, i, CH_TSL]
            ds_valve[b, i, 1] = dt / chp[b, i, CH_TSH]
    # each pressure's change over the step before (Pa): the Newton solve of a step starts
    # from the pressures extrapolated by it (the first step of a call from the old ones)
    dp_prev = np.zeros((2, n))
    dpm_prev = np.zeros(2)
    step = step0
    for it_step in range(n_steps):
        theta_prev = P[P_THETA0] + dtheta * step
        step += 1
        theta = P[P_THETA0] + dtheta * step
        # 1. angle events
        _angle_events(chf, chi, chp, acc, P, sched, ptr, theta_prev, theta, dt)
        # 2. poppet travel
        for b in range(2):
            pman = mech[PP] if b == 0 else mech[PR]
            for i in range(n):
                for w in range(2):
                    k = LS if w == 0 else HS
                    d = LDIR if w == 0 else HDIR
                    # an active movement, and every movement in the paper model, takes the
                    # chamber's own travel time
                    ds = ds_valve[b, i, w]
                    if chi[b, i, d] < 0:
                        chf[b, i, k] = max(0.0, chf[b, i, k] - ds)
                    elif not poppet or chi[b, i, d] == REOPENING:
                        chf[b, i, k] = min(1.0, chf[b, i, k] + ds)
                    elif chf[b, i, k] < 1.0:
                        # semi-implicit Euler on the poppet, the pressures of the step start
                        u = LU if w == 0 else HU
                        if w == 0:
                            a = poppet_opening_acceleration(pl - chf[b, i, CP], lacc, lspr)
                        else:
                            a = poppet_opening_acceleration(chf[b, i, CP] - pman, hacc, 0.0)
                        a *= chp[b, i, CH_ACC]
                        vel = max(chf[b, i, u] + dt * a, 0.0)  # the flow holds it open
                        y = _opening(chf[b, i, k]) + dt * vel
                        if y >= 1.0:
                            chf[b, i, k] = 1.0
                            chf[b, i, u] = 0.0
                        else:
                            chf[b, i, k] = poppet_progress(y)
                            chf[b, i, u] = vel
        # 3. mechanics
        x = mech[X]
        v = mech[V]
        f_p = mech[PP] * P[P_AP] - mech[PR] * P[P_AR]
        f_stop = end_stop_force(x, v, P[P_STROKE], P[P_KSTOP], P[P_CSTOP])
        f_app = f_p - P[P_K] * x - P[P_FLOAD] + f_stop
        if P[P_KARNOPP] > 0.0:
            v, f_fric = karnopp_step(v, f_app, P[P_M], dt, P[P_BC], P[P_FC], P[P_FS],
                                     P[P_VS])
        else:
            f_fric = friction_force(v, P[P_BC], P[P_FC], P[P_FS], P[P_VS], P[P_GAM])
            v = v + dt * (f_app - f_fric) / P[P_M]
        x = x + dt * v
        mech[V] = v
        mech[X] = x
        acc[A_FRIC] += dt * f_fric * v
        acc[A_PISTON] += dt * f_p * v
        acc[A_STOP] -= dt * f_stop * v
        # 4. pressures, one bank at a time
        ct = math.cos(theta)
        st = math.sin(theta)
        for b in range(2):
            if b == 0:
                man = PP
                vman = P[P_VP0] + P[P_AP] * x
                qpiston = -P[P_AP] * v     # dV/dt of the chamber, negated
                vo = VOP
                vacc = P[P_VAP]
                ppre = P[P_PAP0]
            else:
                man = PR
                vman = P[P_VR0] - P[P_AR] * x
                qpiston = P[P_AR] * v
                vo = VOR
                vacc = P[P_VAR]
                ppre = P[P_PAR0]
            pm_old = mech[man]
            cman = vman * _inv_beta(pm_old + patm, beta_cyl, tab_u0, tab_du)
            pacc = accumulator_pressure(mech[vo], vacc, ppre, P[P_KAP], patm)
            for i in range(n):
                # local angle theta_i = theta + 2 pi i / n, via the angle-sum identities
                c = ct * cos_off[i] - st * sin_off[i]
                s_ = st * cos_off[i] + ct * sin_off[i]
                vd = chp[b, i, CH_VD]
                vol = 0.5 * vd * (1.0 - c) + vd
                vdot[i] = 0.5 * vd * omega * s_
                p_old[i] = chf[b, i, CP]
                cap[i] = vol * _inv_beta(p_old[i] + patm, beta_ch, tab_u0, tab_du)
                gh[i] = _opening(chf[b, i, HS]) / kf
                gl[i] = _opening(chf[b, i, LS]) / kfl
                held[i] = chi[b, i, HDIR] < 0 and chi[b, i, HHOLD] != 0
                chf[b, i, CP] = max(p_old[i] + dp_prev[b, i], pmin)   # Newton's start
            pm = max(pm_old + dpm_prev[b], pmin)
            for _newton in range(8):
                sum_q = 0.0
                sum_gr = 0.0
                sum_gs = 0.0
                worst = 0.0
                for i in range(n):
                    pc = chf[b, i, CP]
                    qh, dh = _hpv(gh[i], held[i], pm - pc, dpl2, dphold, gbo)
                    ql = 0.0
                    dl = 0.0
                    if gl[i] > 0.0:
                        ql, dl = _orifice(gl[i], pc - pl, dpl2)
                    # the chamber's leakage to low pressure, and its relief (a shut HPV)
                    gk = chp[b, i, CH_GLEAK]
                    if gk > 0.0:
                        ql += gk * (pc - pl)
                        dl += gk
                    if pc > prel_ch:
                        ql += grel * (pc - prel_ch)
                        dl += grel
                    qh_i[i] = qh
                    ql_i[i] = ql
                    den = cap[i] + dt * (dh + dl)
                    rr[i] = (dt * (qh - ql - vdot[i]) - cap[i] * (pc - p_old[i])) / den
                    ss[i] = dt * dh / den
                    sum_q += qh
                    sum_gr += dh * rr[i]
                    sum_gs += dh * (1.0 - ss[i])
                # accumulator line (oil into the accumulator), empty accumulator cannot give oil
                qa = 0.0
                da = 0.0
                if mech[vo] > 0.0 or pm > pacc:
                    qa, da = _orifice(P[P_KV], pm - pacc, dpl2)
                # relief valve to tank, linear above its cracking pressure
                qrel = 0.0
                drel = 0.0
                if pm > P[P_PREL]:
                    drel = P[P_GREL]
                    qrel = drel * (pm - P[P_PREL])
                num = dt * (-sum_q + sum_gr - qa - qrel + qpiston) - cman * (pm - pm_old)
                dpm = num / (cman + dt * (sum_gs + da + drel))
                pm = max(pm + dpm, pmin)
                worst = abs(dpm)
                for i in range(n):
                    dpc = rr[i] + ss[i] * dpm
                    chf[b, i, CP] = max(chf[b, i, CP] + dpc, pmin)
                    if abs(dpc) > worst:
                        worst = abs(dpc)
                if worst < NEWTON_TOL_PA:
                    break
            mech[man] = pm
            dpm_prev[b] = pm - pm_old
            # 5. accounting with the flows of the last Newton iteration (their pressures are
            # within NEWTON_TOL_PA of the converged ones); passive valves
            qbank = 0.0
            acc[A_OIL_CYL] += pm * cman * (pm - pm_old)
            for i in range(n):
                pc = chf[b, i, CP]
                dp_prev[b, i] = pc - p_old[i]
                qh = qh_i[i]
                ql = ql_i[i]
                qbank -= qh
                acc[A_SHAFT] -= dt * pc * vdot[i]
                loss = dt * (qh * (pm - pc) + ql * (pc - pl))
                acc[A_VALVE] += loss
                if (gh[i] == 0.0 and not held[i] and chi[b, i, PACT] == 0
                        and chi[b, i, MACT] == 0 and chi[b, i, PARM] == 0):
                    acc[A_VALVE_IDLE] += loss
                acc[A_LP] += dt * ql * pl
                acc[A_OIL_CH] += pc * cap[i] * (pc - p_old[i])
                if pc - pm > acc[A_OVER]:
                    acc[A_OVER] = pc - pm
                if trace.shape[0] > 0 and b == trace_bank and i == trace_chamber:
                    r = trace[it_step]
                    r[TR_T] = step * dt
                    r[TR_ANGLE] = (theta + TWO_PI * i / n) % TWO_PI
                    r[TR_P] = pc
                    r[TR_XL] = _opening(chf[b, i, LS])
                    r[TR_XH] = _opening(chf[b, i, HS])
                    r[TR_QH] = qh
                    r[TR_QL] = ql
                    r[TR_PMAN] = pm
                # passive openings and hold releases (act from the next step on)
                if chi[b, i, HDIR] < 0:
                    if chi[b, i, HHOLD]:
                        if chf[b, i, HS] <= 0.0 and pc < pm:
                            chi[b, i, HHOLD] = 0
                    elif pc > pm + crack and chp[b, i, CH_HSTUCK] == 0.0:
                        chi[b, i, HDIR] = 1
                        chf[b, i, HU] = 0.0
                        chi[b, i, LHOLD] = 0
                if chi[b, i, LDIR] < 0 and not chi[b, i, LHOLD] and pc < pl - lcrack:
                    chi[b, i, LDIR] = 1
                    chf[b, i, LU] = 0.0
            if pm > P[P_PREL]:
                acc[A_RELIEF] += dt * P[P_GREL] * (pm - P[P_PREL])
                acc[A_RELIEF_J] += dt * P[P_GREL] * (pm - P[P_PREL]) * pm
            if b == 0:
                acc[A_VOL_P] += dt * qbank
                acc[A_HYD_P] += dt * qbank * pm
            else:
                acc[A_VOL_R] += dt * qbank
                acc[A_HYD_R] += dt * qbank * pm
            if mech[vo] > 0.0 or pm > pacc:
                qa = orifice_flow(P[P_KV], pm - pacc, dpl2)
                mech[vo] = max(mech[vo] + dt * qa, 0.0)
                acc[A_ACCL] += dt * qa * (pm - pacc)
                acc[A_GAS] += dt * qa * pacc
    return step
