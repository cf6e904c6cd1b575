"""Gain files: schema, identity and the runtime's strict validation.

A gain file is JSON written by ``ddhcd design``. The runtime accepts it only if the schema
and version are known, every array has the right shape and only finite numbers, the
fingerprint matches the runtime's own parameters, the sample period matches, and the
closed loop of the design model with these gains is stable. Each refusal raises
:class:`GainError` with a message that says which check failed.

numpy only: the real-time process imports this, never python-control.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.core.errors import GainError

GAIN_SCHEMA = "ddhcd.gains"
GAIN_VERSION = 2          # 2: the tracking form and its feedforward (1 still loads: paper)
GAIN_VERSIONS = (1, 2)
TRACKINGS = ("paper", "servo")   # u = -K x_s (the paper) | the servo form (docs/control.md)
TIMINGS = ("rig", "paper")   # FIR timing of the design model (design.dlti.fir_taps)


C_MEAS = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])  # y = [p_p, p_r, x]


def _canonical(doc: dict[str, Any]) -> bytes:
    body = {k: v for k, v in doc.items() if k not in ("id", "design_time_s")}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def gain_set_id(doc: dict[str, Any]) -> str:
    """Content id of a gain set (12 hex chars of SHA-256 over its canonical JSON)."""
    return hashlib.sha256(_canonical(doc)).hexdigest()[:12]


#: the servo form's ``feedforward`` section of a gain file: its keys (SI units)
FF_KEYS = ("area_piston_m2", "area_rod_m2", "mass_kg", "viscous_ns_per_m",
           "spring_n_per_m", "coulomb_n", "friction_slope_s_per_m", "dead_volume_piston_m3",
           "dead_volume_rod_m3", "bulk_modulus_pa", "accumulator_capacity_piston_m3_per_pa",
           "accumulator_capacity_rod_m3_per_pa", "line_conductance_m3_per_s_pa",
           "flow_per_fraction_piston_m3_s", "flow_per_fraction_rod_m3_s", "lead_s",
           "load_force_n")


@dataclass(frozen=True)
class GainSet:
    """A validated gain set, as numpy arrays."""

    id: str
    kind: str            # "full" or "reduced"
    timing: str
    p: int               # FIR delay states per bank
    n_p: int             # plant states: 4, or 6 with the accumulator pressures
    K_s: np.ndarray      # 2 x n_s, u = -K_s x_s
    L: np.ndarray        # n_p x 3 observer gain, current-estimate form
    Ap: np.ndarray       # 4 x 4 normalised cylinder model
    Bp: np.ndarray       # 4 x 2 (input: bank flows, m^3/s)
    taps_p: np.ndarray   # FIR taps, m^3/s per unit decision
    taps_r: np.ndarray
    norm: np.ndarray     # [p_hat, p_hat, v_hat, x_hat (, p_hat, p_hat)]
    ts: float
    spectral_radius: float
    doc: dict[str, Any]
    tracking: str = "paper"
    feedforward: dict[str, float] | None = None   # the servo form's (FF_KEYS, SI)

    @property
    def n_states(self) -> int:
        return self.K_s.shape[1]


MAX_GAIN_FILE_BYTES = 4 << 20   # a gain document; the default one is 27 kB

# the schema of version 1, every level strict: key -> type (a dict: a nested object)
_NUMBER, _ARRAY = "number", "array"
SCHEMA_V1: dict[str, Any] = {
    "schema": str, "version": int, "id": str, "fingerprint": str,
    "model": {"kind": str, "timing": str, "accumulators": bool, "plant_states": int,
              "states": int, "p": int, "x_lin_m": _NUMBER},
    "normalisation": {"pressure_pa": _NUMBER, "velocity_m_s": _NUMBER, "position_m": _NUMBER},
    "gains": {"K_s": _ARRAY, "L": _ARRAY},
    "design": {"A": _ARRAY, "B": _ARRAY, "C": _ARRAY, "Q": _ARRAY, "R": _ARRAY,
               "Ts": _NUMBER, "Ap": _ARRAY, "Bp": _ARRAY, "taps_piston_m3s": _ARRAY,
               "taps_rod_m3s": _ARRAY},
    "spectral_radius": _NUMBER, "observer_spectral_radius": _NUMBER,
    "design_time_s": _NUMBER, "riccati_S_trace": _NUMBER,
}
# version 2: the same, and the tracking form with the servo form's feedforward
SCHEMA_V2: dict[str, Any] = {**SCHEMA_V1, "tracking": str, "feedforward": dict}
OPTIONAL_V1 = frozenset({"design_time_s", "riccati_S_trace", "observer_spectral_radius",
                         "model.accumulators", "model.states", "model.x_lin_m",
                         "design.Q", "design.R"})


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_schema(obj: Any, schema: dict[str, Any], optional: frozenset[str],
                  path: str = "") -> None:
    """Every key known, of its type; every required key present (GainError otherwise)."""
    where = path.rstrip(".") or "the document"
    if not isinstance(obj, dict):
        raise GainError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    for k in obj:
        if k not in schema:
            raise GainError(f"{path}{k}: unknown key (known in {where}: "
                            f"{', '.join(schema)})")
    for k, typ in schema.items():
        key = f"{path}{k}"
        if k not in obj:
            if key in optional:
                continue
            raise GainError(f"missing key {key!r}")
        v = obj[k]
        if isinstance(typ, dict):
            _check_schema(v, typ, optional, f"{key}.")
        elif typ == _NUMBER:
            if not _is_number(v) or not math.isfinite(v):
                raise GainError(f"{key}: expected a finite number, got {v!r:.40}")
        elif typ == _ARRAY:
            if not isinstance(v, list):
                raise GainError(f"{key}: expected an array of numbers, got "
                                f"{type(v).__name__}")
        elif typ is int:
            if not isinstance(v, int) or isinstance(v, bool):
                raise GainError(f"{key}: expected an integer, got {v!r:.40}")
        elif not isinstance(v, typ):
            raise GainError(f"{key}: expected {typ.__name__}, got {type(v).__name__}")


def _array(doc: dict[str, Any], path: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """The numeric array at ``path`` (dotted), of ``shape``: nested lists of JSON numbers
    only (a string that looks like a number is refused, not converted), all finite."""
    cur: Any = doc
    for part in path.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise GainError(f"missing key {path!r}")
        cur = cur[part]

    def numbers(x: Any, depth: int) -> None:
        if depth == 0:
            if not _is_number(x):
                raise GainError(f"{path}: expected numbers, found {type(x).__name__} "
                                f"{x!r:.40}")
            return
        if not isinstance(x, list):
            raise GainError(f"{path}: expected {len(shape)}-dimensional nested arrays")
        for item in x:
            numbers(item, depth - 1)

    numbers(cur, len(shape))
    try:
        a = np.asarray(cur, dtype=float)
    except (TypeError, ValueError):  # ragged
        raise GainError(f"{path}: not a rectangular numeric array") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape,
                                                                              strict=True)):
        raise GainError(f"{path}: wrong shape {a.shape}, expected "
                        f"{tuple('n' if s is None else s for s in shape)}")
    if not np.all(np.isfinite(a)):
        raise GainError(f"{path}: contains a non-finite number (NaN or inf)")
    return a


def validate(doc: Any, fingerprint: str, sample_period_s: float) -> GainSet:
    """Check a gain document against the runtime's parameters; return the gain set."""
    if not isinstance(doc, dict):
        raise GainError("not a JSON object")
    if doc.get("schema") != GAIN_SCHEMA:
        raise GainError(f"unknown schema {doc.get('schema')!r:.60} (expected {GAIN_SCHEMA!r})")
    version = doc.get("version")
    if version not in GAIN_VERSIONS or isinstance(version, bool):
        raise GainError(f"unknown version {version!r:.20} (known: "
                        f"{', '.join(map(str, GAIN_VERSIONS))})")
    _check_schema(doc, SCHEMA_V2 if version == 2 else SCHEMA_V1,
                  OPTIONAL_V1 | {"feedforward"})
    if doc["fingerprint"] != fingerprint:
        raise GainError(f"fingerprint {doc['fingerprint']!r:.40} is for other parameters "
                        f"(this controller: {fingerprint!r})")
    if gain_set_id(doc) != doc["id"]:
        raise GainError("id does not match the content (the file was edited or corrupted)")
    model = doc["model"]
    kind, timing = model["kind"], model["timing"]
    if kind not in ("full", "reduced"):
        raise GainError(f"model.kind {kind!r:.40} unknown (full or reduced)")
    if timing not in TIMINGS:
        raise GainError(f"model.timing {timing!r:.40} unknown ({' or '.join(TIMINGS)})")
    p = model["p"]
    if not 0 <= p <= 64:
        raise GainError(f"model.p must lie in 0..64, got {p!r}")
    n_p = model["plant_states"]
    if n_p not in (4, 6):
        raise GainError(f"model.plant_states must be 4 or 6, got {n_p!r}")
    n_t = n_p + 2 * p + 2 if kind == "full" else n_p
    n_s = n_t + 2
    K_s = _array(doc, "gains.K_s", (2, n_s))
    L = _array(doc, "gains.L", (n_p, 3))
    A = _array(doc, "design.A", (n_t, n_t))
    B = _array(doc, "design.B", (n_t, 2))
    C = _array(doc, "design.C", (2, n_t))
    Ap = _array(doc, "design.Ap", (n_p, n_p))
    Bp = _array(doc, "design.Bp", (n_p, 2))
    taps_p = _array(doc, "design.taps_piston_m3s", (p + 1,))
    taps_r = _array(doc, "design.taps_rod_m3s", (p + 1,))
    ts = doc["design"]["Ts"]
    if not math.isclose(ts, sample_period_s, rel_tol=1e-9):
        raise GainError(f"design.Ts {ts!r} does not match the sample period "
                        f"{sample_period_s!r} s")
    nd = doc["normalisation"]
    norm = np.array([nd["pressure_pa"], nd["pressure_pa"], nd["velocity_m_s"],
                     nd["position_m"]] + [nd["pressure_pa"]] * (n_p - 4), dtype=float)
    if not np.all(norm > 0):
        raise GainError("normalisation: values must be positive")
    As = np.block([[A, np.zeros((n_t, 2))], [-C, np.eye(2)]])
    Bs = np.vstack([B, np.zeros((2, 2))])
    rho = float(np.abs(np.linalg.eigvals(As - Bs @ K_s)).max())
    if not rho < 1.0:
        raise GainError(f"unstable: the closed loop of the design model has spectral radius "
                        f"{rho:.6f} >= 1")
    Cm = np.hstack([C_MEAS, np.zeros((3, n_p - 4))])
    rho_obs = float(np.abs(np.linalg.eigvals(Ap - L @ Cm @ Ap)).max())
    if not rho_obs < 1.0:
        raise GainError(f"unstable observer: spectral radius {rho_obs:.6f} >= 1")
    tracking = doc.get("tracking", "paper")
    if tracking not in TRACKINGS:
        raise GainError(f"tracking {tracking!r:.40} unknown ({' or '.join(TRACKINGS)})")
    ff = None
    if tracking == "servo":
        ff = _feedforward(doc.get("feedforward"))
    elif "feedforward" in doc:
        raise GainError("feedforward: only a servo gain set has one")
    return GainSet(doc["id"], kind, timing, p, n_p, K_s, L, Ap, Bp, taps_p, taps_r, norm,
                   float(ts), rho, doc, tracking, ff)


def _feedforward(sec: Any) -> dict[str, float]:
    """The servo form's feedforward section: every key of FF_KEYS, a finite number, the
    physical ones positive (a zero area or mass cannot be inverted)."""
    if not isinstance(sec, dict):
        raise GainError("feedforward: a servo gain set needs its feedforward section")
    for k in sec:
        if k not in FF_KEYS:
            raise GainError(f"feedforward.{k}: unknown key (known: {', '.join(FF_KEYS)})")
    out = {}
    for k in FF_KEYS:
        if k not in sec:
            raise GainError(f"missing key 'feedforward.{k}'")
        v = sec[k]
        if not _is_number(v) or not math.isfinite(v):
            raise GainError(f"feedforward.{k}: expected a finite number, got {v!r:.40}")
        positive = ("area_piston_m2", "area_rod_m2", "mass_kg", "bulk_modulus_pa",
                    "flow_per_fraction_piston_m3_s", "flow_per_fraction_rod_m3_s")
        # the load force may pull (< 0); everything else is a size or a coefficient
        if (v < 0 and k != "load_force_n") or (v == 0 and k in positive):
            raise GainError(f"feedforward.{k}: must be {'positive' if v == 0 else 'non-negative'}"
                            f", got {v!r}")
        out[k] = float(v)
    return out


def read_bytes(path: str | Path) -> bytes:
    """A gain file's bytes (at most one more than MAX_GAIN_FILE_BYTES); GainError if it
    cannot be read."""
    try:
        with open(path, "rb") as fh:
            return fh.read(MAX_GAIN_FILE_BYTES + 1)
    except IsADirectoryError:
        raise GainError(f"{path}: is a directory") from None
    except OSError as exc:
        raise GainError(f"{path}: cannot read: {exc.strerror}") from None


def read_document(path: str | Path) -> dict[str, Any]:
    """A gain file's JSON document (not yet validated); GainError if it cannot be read or
    is not JSON text."""
    data = read_bytes(path)
    try:
        return decode_document(data)
    except GainError as exc:
        raise GainError(f"{path}: {exc}") from None


MAX_INT_DIGITS = 18  # an integer of a gain file (a version, a count): an int64's digits


def _parse_int(text: str) -> int:
    """A JSON integer, refused past ``MAX_INT_DIGITS`` digits: a 400-digit one overflowed
    every float conversion after it, and one of 5000 exceeded Python's own limit."""
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise GainError(f"an integer of {len(text.lstrip('-'))} digits (at most "
                        f"{MAX_INT_DIGITS}): {text[:12]}...")
    return int(text)


def decode_document(data: bytes | str) -> Any:
    """JSON text -> document; GainError for anything that is not (too large, not UTF-8,
    not JSON, nested too deeply for the parser, an integer too long for any field)."""
    if len(data) > MAX_GAIN_FILE_BYTES:
        raise GainError(f"larger than {MAX_GAIN_FILE_BYTES} bytes")
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        return json.loads(text, parse_int=_parse_int)
    except UnicodeDecodeError:
        raise GainError("not a text file (a gain file is UTF-8 JSON)") from None
    except json.JSONDecodeError as exc:
        raise GainError(f"not valid JSON: {exc}") from None
    except RecursionError:
        raise GainError("not a gain file: JSON nested too deeply") from None


def load(path: str | Path, fingerprint: str, sample_period_s: float) -> GainSet:
    """Read and validate a gain file."""
    doc = read_document(path)
    try:
        return validate(doc, fingerprint, sample_period_s)
    except GainError as exc:
        raise GainError(f"{path}: {exc}") from None


def parse(text: str | bytes, fingerprint: str, sample_period_s: float) -> GainSet:
    """Validate a gain document given as JSON text (an upload)."""
    return validate(decode_document(text), fingerprint, sample_period_s)


def default_gains_path() -> Path:
    """The gain file shipped for the default parameters (``ddhcd design`` output)."""
    return Path(str(resources.files("ddhcd_rt").joinpath("data/gains_default.json")))


def dump(doc: dict[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
