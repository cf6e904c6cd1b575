"""Elemental laws of the drive (paper Eqs. 1-10 with the corrections of docs/model.md).

Each function is written with plain arithmetic and numpy ufuncs so that the same source
serves two integrators: the numba fixed-step kernel (``model.py`` compiles these with
``numba.njit``) and the scipy reference solver (``reference.py`` calls them on numpy
arrays). Units are SI. Pressures are gauge (Pa) everywhere except where a gas law needs them
absolute: :func:`bulk_modulus` takes an absolute pressure.
"""

from __future__ import annotations

import numpy as np


def orifice_flow(g: float, dp: float, dp_lam2: float) -> float:
    """Regularised orifice flow (m^3/s) in the direction of ``dp`` (Pa).

    Eq. 10, ``Q = g sqrt|dp| sgn(dp)`` with ``g = x/k_f`` (m^3/(s sqrt(Pa))), made smooth
    at ``dp = 0``: ``Q = g dp / (dp^2 + dp_lam^2)^(1/4)``. It tends to the square-root law
    for ``|dp| >> dp_lam`` and is linear (laminar) for ``|dp| << dp_lam``, with slope
    ``g / sqrt(dp_lam)``. ``dp_lam2`` is ``dp_lam**2`` (Pa^2).
    """
    return g * dp / np.sqrt(np.sqrt(dp * dp + dp_lam2))


def orifice_dflow(g: float, dp: float, dp_lam2: float) -> float:
    """d(orifice_flow)/d(dp) in m^3/(s Pa); always >= 0."""
    r = np.sqrt(np.sqrt(dp * dp + dp_lam2))
    return g * (0.5 * dp * dp + dp_lam2) / (r * r * r * r * r)


def bulk_modulus(p: float, beta_f: float, eps: float, p0: float, kappa: float) -> float:
    """Effective bulk modulus (Pa) of oil with entrained air at ABSOLUTE pressure ``p``.

    The form commonly cited from Andersen & Hansen (2003) (docs/model.md, "Effective bulk
    modulus")::

        beta = [(1-eps) e^{(p0-p)/bF} + eps (p0/p)^{1/k}]
               / [((1-eps)/bF) e^{(p0-p)/bF} + eps/(k p0) (p0/p)^{(k+1)/k}]

    ``eps`` is the free-air volume fraction at ``p0``, ``kappa`` the air's polytropic
    exponent, ``beta_f`` the pure-oil modulus (beta_max of the tables). Checked in the tests:
    it tends to ``beta_f`` at high pressure and to ``kappa p`` (the gas) as p -> 0.
    """
    e = np.exp((p0 - p) / beta_f)
    r = p0 / p
    num = (1.0 - eps) * e + eps * r ** (1.0 / kappa)
    den = (1.0 - eps) / beta_f * e + eps / (kappa * p0) * r ** ((kappa + 1.0) / kappa)
    return num / den


def friction_force(v: float, b_c: float, f_c: float, f_s: float, v_s: float,
                   gamma: float) -> float:
    """Friction (N) opposing velocity ``v`` (m/s); Eq. 2 with its typo corrected.

    ``B_c v + (F_c + (F_s - F_c) e^{-|v/v_s|}) tanh(gamma v)``: the Stribeck excess decays
    with speed, the Coulomb level does not (the paper prints the exponential outside).
    """
    return b_c * v + (f_c + (f_s - f_c) * np.exp(-np.abs(v / v_s))) * np.tanh(gamma * v)


def slip_friction(v: float, b_c: float, f_c: float, f_s: float, v_s: float) -> float:
    """Friction (N) of a sliding piston, ``v != 0``: Eq. 2 (typo corrected) with the sign
    of v for its tanh, the slip law of the Karnopp model (the stick is decided apart)."""
    return b_c * v + (f_c + (f_s - f_c) * np.exp(-np.abs(v / v_s))) * np.sign(v)


def karnopp_step(v: float, f_app: float, m: float, dt: float, b_c: float, f_c: float,
                 f_s: float, v_s: float) -> tuple[float, float]:
    """One explicit step of the Karnopp friction model: (new velocity, friction force).

    ``f_app`` (N) is every force on the piston but friction. Sliding, the slip law acts;
    at rest, or where the slip law would carry the velocity through zero within the step,
    the friction that stops the piston within this step, f = f_app + m v / dt, is
    static friction if |f| <= F_s (the piston sticks: v = 0 exactly), else the piston
    breaks away against F_s. Stable at any step: a stuck piston stays put under any net
    force below the break-away force, and no chattering about v = 0.
    """
    if v != 0.0:
        # slip_friction, inline (the kernel compiles this function on its own)
        f_slip = b_c * v + (f_c + (f_s - f_c) * np.exp(-np.abs(v / v_s))) * np.sign(v)
        v_try = v + dt * (f_app - f_slip) / m
        if v_try * v > 0.0:
            return v_try, f_slip
    f_need = f_app + m * v / dt
    if abs(f_need) <= f_s:
        return 0.0, f_need
    f = f_s if f_need > 0.0 else -f_s
    return v + dt * (f_app - f) / m, f


def static_piston_pressure(x: float, p_rod: float, k: float, f_load: float, a_p: float,
                           a_r: float) -> float:
    """Piston-side pressure (Pa) that holds the load at rest at ``x`` (m) against the rod
    side at ``p_rod``: (K x + F_load + p_rod A_r) / A_p."""
    return (k * x + f_load + p_rod * a_r) / a_p


def load_storage(m: float, k: float, f_load: float, x0: float, v0: float, x1: float,
                 v1: float) -> dict[str, float]:
    """What the load stores from (x0, v0) to (x1, v1), in J: its kinetic energy, the
    spring's, and the work against the constant load force."""
    return {"kinetic_j": 0.5 * m * (v1 * v1 - v0 * v0),
            "spring_j": 0.5 * k * (x1 * x1 - x0 * x0),
            "load_j": f_load * (x1 - x0)}


def end_stop_force(x: float, v: float, stroke: float, k: float, c: float) -> float:
    """Contact force (N) of the two end stops: a stiff damped contact, push only.

    Below 0 or above ``stroke`` the stop acts as a spring ``k`` (N/m) with damper ``c``
    (N s/m); the force is clipped so that it never pulls the piston back into the stop.
    """
    lo = np.minimum(x, 0.0)
    hi = np.maximum(x - stroke, 0.0)
    f_lo = np.maximum(-k * lo - c * v, 0.0) * (lo < 0.0)
    f_hi = np.minimum(-k * hi - c * v, 0.0) * (hi > 0.0)
    return f_lo + f_hi


def accumulator_pressure(v_oil: float, v_acc: float, p_pre: float, kappa: float,
                         p_atm: float) -> float:
    """Gauge pressure (Pa) of an adiabatic accumulator holding ``v_oil`` (m^3) of oil.

    Eq. 5 corrected, on absolute pressures: ``p + p_atm = (p_pre + p_atm)
    (V_A / (V_A - V_oil))^kappa``; an empty accumulator (``v_oil <= 0``) sits at its
    pre-charge ``p_pre`` (gauge).
    """
    vo = np.maximum(v_oil, 0.0)
    return (p_pre + p_atm) * (v_acc / (v_acc - vo)) ** kappa - p_atm


def poppet_position(s: float) -> float:
    """Normalised poppet opening (0 closed, 1 open) from travel progress ``s`` in [0, 1].

    Constant acceleration over the first half of the travel and constant deceleration over
    the second (the paper's Fig. 3): ``2 s^2`` then ``1 - 2 (1-s)^2``.
    """
    m = np.minimum(s, 0.5)
    n = np.maximum(s - 0.5, 0.0)
    return 2.0 * m * m + 2.0 * n - 2.0 * n * n


def poppet_progress(y: float) -> float:
    """Inverse of :func:`poppet_position`: the travel progress s in [0, 1] at which the
    constant-acceleration profile has the opening ``y`` in [0, 1]."""
    if y <= 0.5:
        return np.sqrt(0.5 * max(y, 0.0))
    return 1.0 - np.sqrt(0.5 * max(1.0 - y, 0.0))


def poppet_opening_acceleration(dp: float, per_pa: float, spring: float) -> float:
    """Acceleration (lift fractions per s^2) of a poppet pushed open by ``dp`` (Pa) across
    its seat and a spring (``spring``, lift fractions per s^2): the force balance
    (seat area dp + spring force) / (moving mass x lift); a pressure against the opening
    direction brakes it."""
    return per_pa * dp + spring


def karnopp_band_acceleration(v: float, f_app: float, m: float, b_c: float, f_c: float,
                              f_s: float, v_s: float, band: float, tau: float) -> float:
    """dv/dt (m/s^2) of a piston under ``f_app`` (N, every force but friction) with the
    Karnopp model in a form for continuous (adaptive) solvers.

    Inside the stick band ``band`` (m/s) friction is the force that would bring the
    piston to rest within ``tau`` (s), f_app + m v / tau, limited to the break-away force
    F_s, blended linearly in |v| / band into the slip law (:func:`slip_friction`) at the
    band's edge, so the law is continuous in v (a solver does not chatter on a
    discontinuity there). A piston under less than F_s is held; under more it breaks
    away against F_s. The fixed-step kernel decides the stick per step instead
    (:func:`karnopp_step`); the two agree while the piston slides and both hold a stuck one.
    """
    if abs(v) >= band:
        return (f_app - slip_friction(v, b_c, f_c, f_s, v_s)) / m
    stick = min(f_s, max(-f_s, f_app + m * v / tau))
    w = abs(v) / band
    edge = slip_friction(band if v >= 0.0 else -band, b_c, f_c, f_s, v_s)
    return (f_app - ((1.0 - w) * stick + w * edge)) / m
