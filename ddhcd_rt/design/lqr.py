"""Offline control design: LQR with integral action (Eqs. 30-34) and a steady-state
Kalman filter, written to a versioned gain file. Uses python-control (design extra)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.gains import GAIN_SCHEMA, GAIN_VERSION, gain_set_id
from ddhcd_rt.control.model import DLTIModel, augment_integral, build_model, c_meas
from ddhcd_rt.core.errors import DesignError


def weights(params: Params, model: DLTIModel) -> tuple[np.ndarray, np.ndarray]:
    """Q = diag(0, ..., 0, q_x, q_p) on the integral states, R = diag(r_p, r_r)."""
    c = params.control
    n = model.n_states
    Q = np.zeros((n, n))
    Q[-2, -2] = c.q_integral_position
    Q[-1, -1] = c.q_integral_pressure
    return Q, np.diag([c.r_piston, c.r_rod])


def measurement_variances(params: Params, pressure_step_pa: float, position_step_m: float
                          ) -> tuple[float, float]:
    """The variance of a pressure reading (Pa^2) and of a position reading (m^2) as the
    controller receives them: the sensor's noise, its resolution and the signal's step on
    the wire, each step a uniform error of step^2 / 12."""
    s = params.sensors
    var_p = s.pressure_noise_pa ** 2 + pressure_step_pa ** 2 / 12
    var_x = (s.position_noise_m ** 2 + s.position_resolution_m ** 2 / 12
             + position_step_m ** 2 / 12)
    return var_p, var_x


def observer_gain(model: DLTIModel, params: Params) -> np.ndarray:
    """Steady-state Kalman gain M (n_p x 3, current-estimate form) of the cylinder model,
    measured p_p, p_r, x.

    Process noise enters with the bank flows (the modulator's quantisation makes the
    flow about one chamber's increment uncertain per sample) and as a force on the piston
    (friction); measurement noise is the sensors' (``params.sensors``): each reading's
    white noise, its resolution and the CAN signal's step (both uniform: step^2 / 12), in
    normalised units (docs/control.md, "Estimator").
    """
    import control

    from ddhcd_rt.wire.protocol import POSITION_LSB_M, PRESSURE_LSB_PA

    k_p, k_r = model.taps_p.max(), model.taps_r.max()
    n = model.norm
    # a force disturbance of the size of the Coulomb friction, which Eq. 19 leaves out:
    # one sample of it changes the (normalised) velocity by F_c T_s / (M v_hat)
    c = params.cylinder
    dv = c.coulomb_friction_n * model.ts / (c.mass_kg * n.velocity_m_s)
    G = np.hstack([model.Bp, np.eye(model.n_p)[:, [2]]])
    qn = np.diag([k_p ** 2, k_r ** 2, dv ** 2])
    var_p, var_x = measurement_variances(params, PRESSURE_LSB_PA, POSITION_LSB_M)
    rn = np.diag([var_p / n.pressure_pa ** 2, var_p / n.pressure_pa ** 2,
                  var_x / n.position_m ** 2])
    C = c_meas(model.n_p)
    _, P, _ = control.dlqe(model.Ap, G, C, qn, rn)
    P = np.asarray(P)
    # dlqe's L is the predictor-form gain; the runtime uses the current estimate
    # x(k|k) = x(k|k-1) + M (y(k) - C x(k|k-1)), with M from the a-priori covariance P
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + rn)


def design(params: Params, kind: str = "full", timing: str | None = None,
           accumulators: bool | None = None, tracking: str | None = None,
           coulomb: bool = True) -> dict[str, Any]:
    """Design the controller and return the gain-file document.

    ``tracking``: ``paper`` (u = -K x_s, the paper's law) or ``servo`` (the same K in the
    servo form with the model-inverse feedforward, docs/control.md); default
    ``control.tracking``. ``coulomb``: the servo feedforward includes the Coulomb term.
    """
    import control

    from ddhcd_rt.control.gains import TRACKINGS
    from ddhcd_rt.control.model import feedforward_section

    tracking = params.control.tracking if tracking is None else tracking
    if tracking not in TRACKINGS:
        raise DesignError(f"tracking must be one of {', '.join(TRACKINGS)}, got {tracking!r}")

    t0 = time.perf_counter()
    model = build_model(params, kind, timing, accumulators)
    As, Bs = augment_integral(model.At, model.Bt, model.Ct)
    Q, R = weights(params, model)
    try:
        K, S, _ = control.dlqr(As, Bs, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"closed loop not stable: the Riccati equation (Eq. 34) has no "
                          f"stabilising solution for these weights ({exc})") from None
    K = np.asarray(K)
    rho = float(np.abs(np.linalg.eigvals(As - Bs @ K)).max())
    if not rho < 1.0:
        raise DesignError(f"closed loop not stable: spectral radius {rho:.6f} >= 1")
    L = observer_gain(model, params)
    rho_obs = float(np.abs(np.linalg.eigvals(model.Ap - L @ c_meas(model.n_p) @ model.Ap)).max())
    elapsed = time.perf_counter() - t0
    doc: dict[str, Any] = {
        "schema": GAIN_SCHEMA,
        "version": GAIN_VERSION,
        "fingerprint": params.fingerprint(),
        "model": {"kind": kind, "timing": model.timing, "accumulators": model.accumulators,
                  "plant_states": model.n_p, "states": model.n_states, "p": model.p,
                  "x_lin_m": model.x_lin},
        "normalisation": {"pressure_pa": model.norm.pressure_pa,
                          "velocity_m_s": model.norm.velocity_m_s,
                          "position_m": model.norm.position_m},
        "gains": {"K_s": K.tolist(), "L": L.tolist()},
        "design": {"A": model.At.tolist(), "B": model.Bt.tolist(), "C": model.Ct.tolist(),
                   "Q": Q.tolist(), "R": R.tolist(), "Ts": model.ts,
                   "Ap": model.Ap.tolist(), "Bp": model.Bp.tolist(),
                   "taps_piston_m3s": model.taps_p.tolist(),
                   "taps_rod_m3s": model.taps_r.tolist()},
        "spectral_radius": rho,
        "observer_spectral_radius": rho_obs,
        "design_time_s": elapsed,
        "riccati_S_trace": float(np.trace(S)),
        "tracking": tracking,
    }
    if tracking == "servo":
        doc["feedforward"] = feedforward_section(params, model, coulomb)
    doc["id"] = gain_set_id(doc)
    return doc
