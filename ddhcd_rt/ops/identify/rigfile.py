"""RIG.toml: the fit as a config file (``--config RIG.toml`` for design, simulate,
loopback, run). It holds every key the base config sets apart from the shipped defaults,
each fitted parameter with its 95 % interval and whether the data determined it as a
comment, and the sensors' noise the ``sensors`` step measured (the estimator's
covariances are designed from them). Written once: an existing file is never
overwritten."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from ddhcd_rt.config.params import Params, default_params, load_params
from ddhcd_rt.core.errors import UsageError


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)   # a TOML basic string: JSON's escapes are TOML's
    raise TypeError(f"no TOML form for {v!r}")


def sensor_figures(sensors: dict[str, Any] | None) -> dict[str, float]:
    """The ``[sensors]`` keys a sensors step's summary measured: each pressure
    transducer's noise (their mean, Pa) and the position sensor's (m)."""
    if not sensors:
        return {}
    out: dict[str, float] = {}
    pn = sensors.get("pressure_noise_bar") or {}
    vals = [float(v) for v in pn.values() if isinstance(v, (int, float)) and v > 0]
    if vals:
        out["pressure_noise_pa"] = sum(vals) / len(vals) * 1e5
    xn = sensors.get("position_noise_um")
    if isinstance(xn, (int, float)) and xn > 0:
        out["position_noise_m"] = float(xn) * 1e-6
    return out


def rig_document(fitted: Params, rows: list[dict[str, Any]],
                 extra: dict[str, dict[str, float]], header: list[str]) -> str:
    """The text of RIG.toml: ``fitted``'s keys that differ from the shipped defaults or
    that were fitted (``rows``: the fit's table) or set (``extra``: section -> key ->
    value), with the fit's figures as comments (``write_rig`` checks it loads)."""
    defaults = default_params().to_dict()
    fit = fitted.to_dict()
    for sec, kv in extra.items():
        fit[sec].update(kv)
    notes = {r["name"]: r for r in rows}
    lines = [f"# {h}" for h in header] + [""]
    for sec, kv in fit.items():
        keys = [k for k, v in kv.items()
                if v != defaults[sec][k] or f"{sec}.{k}" in notes or k in extra.get(sec, {})]
        if not keys:
            continue
        lines.append(f"[{sec}]")
        for k in keys:
            line = f"{k} = {_toml_value(kv[k])}"
            r = notes.get(f"{sec}.{k}")
            if r is not None:
                line += (f"  # fitted: +- {r['ci95']:.3g} (95 %)"
                         + ("" if r["determined"] else
                            "; NOT determined by the data: " + r.get("note", r["would_determine"])))
            elif k in extra.get(sec, {}):
                line += "  # measured by the sensors step"
            lines.append(line)
        lines.append("")
    return "\n".join(lines)


def write_rig(path: Path, text: str) -> Params:
    """Write RIG.toml (never over an existing file) and load it back as a config (a
    text that is no valid config is not written: UsageError)."""
    if path.exists():
        raise UsageError(f"--out {path}: exists; it is never overwritten")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    try:
        params = load_params(tmp)
    except Exception:
        tmp.unlink()
        raise
    tmp.rename(path)
    return params
