"""``ddhcd identify --check SPECIMEN``: what an identification is worth on a specimen
whose parameters are known (the controller and the fit never read them; this check
does, afterwards): each fitted parameter against the specimen's, the cylinder side's
effective bulk modulus at the experiments' pressures, and three gain sets tracking the
specimen offline (lock-step, its sensors on): designed from the fit, designed from the
specimen's true parameters, and the shipped set. Targets (issue 25): the identifiable
parameters within ``PARAMETER_TOLERANCE``; the fit's gains at most ``RMS_RATIO`` times
the true gains' RMS, and below the shipped gains'."""

from __future__ import annotations

from typing import Any

from ddhcd_rt.config.params import Params
from ddhcd_rt.ops.identify.fit import FitResult, config_value, effective_bulk_modulus

#: the parameters with a tolerance target, and it (relative)
PARAMETER_TOLERANCE = {
    "cylinder.coulomb_friction_n": 0.10,
    "cylinder.viscous_friction_ns_per_m": 0.10,
    "accumulator.precharge_piston_pa": 0.10,
    "accumulator.precharge_rod_pa": 0.10,
    "accumulator.line_coefficient_m3_per_s_sqrt_pa": 0.10,
}
BULK_TOLERANCE = 0.10
RMS_RATIO = 1.15
CHECK_SECONDS = 10.0   # the offline closed loop on the config's reference (s)
CHECK_SEED = 7         # the specimen's sensor noise in the three runs (the same for each)


def _rms(base: Params, belief: Params, doc: dict[str, Any], specimen: Any) -> float:
    """The RMS position error (m, after the start's transient) of the gains ``doc`` with
    the controller believing ``belief``, against ``specimen`` on ``base``."""
    from ddhcd_rt.control.gains import validate
    from ddhcd_rt.ops.simulate import RigSetup, simulate

    gains = validate(doc, belief.fingerprint(), belief.ddm.sample_period_s)
    res = simulate(base, gains, duration_s=CHECK_SECONDS, controller_params=belief,
                   rig=RigSetup(specimen, sensors_on=True, seed=CHECK_SEED))
    return float(res.metrics["rms_position_error_after_transient_m"])


def check(base: Params, result: FitResult, specimen: Any,
          pressures_pa: tuple[float, float]) -> dict[str, Any]:
    """``result`` (a fit on ``base``) against ``specimen`` (plant_emulator.specimen);
    ``pressures_pa``: the mean cylinder pressures (piston side, rod side) of the
    experiments, where the effective bulk modulus is compared."""
    import json

    from ddhcd_rt.control.gains import default_gains_path
    from ddhcd_rt.design.lqr import design

    truth = specimen.rig_params(base)
    rows = []
    ok = True
    for r in result.table:
        true = config_value(truth, r["name"])
        err = (r["value"] - true) / abs(true) if true else None
        tol = PARAMETER_TOLERANCE.get(r["name"])
        row = {"name": r["name"], "fitted": r["value"], "true": true,
               "error": None if err is None else round(err, 4), "determined": r["determined"]}
        if tol is not None:
            row["within"] = err is not None and abs(err) <= tol
            row["tolerance"] = tol
            ok &= row["within"]
        rows.append(row)
    bulk = []
    for side, p in zip(("piston", "rod"), pressures_pa, strict=True):
        b_fit = effective_bulk_modulus(result.params, p)
        b_true = effective_bulk_modulus(truth, p)
        err = (b_fit - b_true) / b_true
        bulk.append({"side": side, "pressure_bar": round(p / 1e5, 2), "fitted_pa": b_fit,
                     "true_pa": b_true, "error": round(err, 4),
                     "within": abs(err) <= BULK_TOLERANCE})
        ok &= abs(err) <= BULK_TOLERANCE
    shipped = json.loads(default_gains_path().read_text())
    rms = {"fitted": _rms(base, result.params, design(result.params), specimen),
           "true": _rms(base, truth, design(truth), specimen)}
    if shipped["fingerprint"] == base.fingerprint():
        rms["shipped"] = _rms(base, base, shipped, specimen)
    else:   # the shipped set is for the shipped config: the base's own design in its place
        rms["shipped"] = _rms(base, base, design(base), specimen)
    ratio = rms["fitted"] / rms["true"]
    gains_ok = ratio <= RMS_RATIO and rms["fitted"] < rms["shipped"]
    return {"specimen": specimen.source, "parameters": rows, "bulk_modulus": bulk,
            "rms_position_error_mm": {k: round(v * 1e3, 4) for k, v in rms.items()},
            "rms_ratio_fitted_to_true": round(ratio, 4), "rms_ratio_target": RMS_RATIO,
            "parameters_ok": bool(ok), "gains_ok": bool(gains_ok),
            "ok": bool(ok and gains_ok)}
