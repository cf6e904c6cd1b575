"""The experiments ``ddhcd identify`` fits to, read from a commissioning's directory and
checked before anything is fitted: the directory is a commissioning's, recorded against
this config; the step ran to its end (no limit tripped) and its recording holds every
sample of it (a truncated log ends early: python-can's readers stop at the last whole
object without a word); the rig in it turned at the config's speed. Each refusal says
what is missing and exits 2 (``IdentifyError``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.core.errors import IdentifyError
from ddhcd_rt.ops.commission.experiment import rig_samples

#: the steps whose recordings are fitted or validated on, in the order they are tried
STEPS = ("excite", "verify")
#: the share of a step's samples its longest gap-free run must hold
MIN_COVERAGE = 0.9


@dataclass
class Experiment:
    """One step's recording, decoded: sample ``k0 + j`` for j in 0..N-1, the position
    (m) and the cylinder pressures (Pa gauge) the rig measured there; ``modes[j]`` what
    the rig applied at ``k0 + j`` (its echo in the frames of ``k0 + j + 1``), for j < N-1;
    ``acc``: (j, piston, rod) each accumulator reading (Pa) and the sample it came
    with."""

    name: str
    k0: int
    x: np.ndarray
    p_piston: np.ndarray
    p_rod: np.ndarray
    modes: np.ndarray             # int8[N - 1, 2]
    acc: np.ndarray               # float[M, 3]: j, piston, rod
    shaft_rpm: float

    @property
    def n(self) -> int:
        return int(self.x.size)

    def part(self, lo: int, hi: int, name: str) -> Experiment:
        """Samples ``lo..hi-1`` of it (indices relative to ``k0``), as an experiment."""
        a = self.acc[(self.acc[:, 0] >= lo) & (self.acc[:, 0] < hi)].copy()
        a[:, 0] -= lo
        return Experiment(name, self.k0 + lo, self.x[lo:hi], self.p_piston[lo:hi],
                          self.p_rod[lo:hi], self.modes[lo:hi - 1], a, self.shaft_rpm)


def _decode(path: Path) -> dict[int, dict[str, Any]]:
    """Every rig sample of a recording (``commission.experiment.rig_samples``); a file
    python-can cannot read, or a damaged one, is an IdentifyError naming it."""
    try:
        return rig_samples(path)
    except Exception as exc:   # python-can raises what its format's reader meets
        raise IdentifyError(f"{path}: cannot read the recording (damaged, or no log): "
                            f"{exc}") from None


def read_experiment(path: Path, name: str, first: int | None = None,
                    samples: int | None = None) -> Experiment:
    """A step's recording: the longest run of complete samples with no gap (the echo of
    each sample is in the next one's frames); ``first``/``samples`` (the step's summary):
    the run must cover that span, else the recording is truncated or has lost samples."""
    rows = _decode(path)
    ks = sorted(k for k, r in rows.items() if "p" in r and "x" in r and "a" in r)
    if len(ks) < 2:
        raise IdentifyError(f"{path}: no complete rig sample in the recording (a log of "
                            "another bus, or empty)")
    ka = np.array(ks)
    breaks = np.flatnonzero(np.diff(ka) != 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks + 1, [ka.size]])
    longest = int(np.argmax(ends - starts))
    run = ka[starts[longest]:ends[longest]]
    if first is not None and samples is not None:
        want_lo, want_hi = first, first + samples
        if ka[-1] < want_hi:
            raise IdentifyError(
                f"{path}: truncated: the recording ends at sample {int(ka[-1])}, the {name} "
                f"step ran to {want_hi} (a log cut short: record the step again)")
        span = max(0, min(int(run[-1]), want_hi) - max(int(run[0]), want_lo) + 1)
        if span < MIN_COVERAGE * samples:
            raise IdentifyError(
                f"{path}: samples lost: its longest run without a gap covers {span} of the "
                f"{samples} samples of the {name} step")
    k0 = int(run[0])
    x = np.array([rows[k]["x"] for k in run])
    pp = np.array([rows[k]["p"][0] for k in run])
    pr = np.array([rows[k]["p"][1] for k in run])
    modes = np.array([rows[k]["a"] for k in run[1:]], dtype=np.int8)
    acc = np.array([(k - k0, *rows[k]["acc"]) for k in run if "acc" in rows[k]],
                   dtype=float).reshape(-1, 3)
    rpm = float(np.median([rows[k]["rpm"] for k in run]))
    return Experiment(name, k0, x, pp, pr, modes, acc, rpm)


def _json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise IdentifyError(f"{path}: cannot read it: {exc}") from None


def load_experiments(directory: Path, params: Params,
                     skipped: dict[str, str] | None = None) -> dict[str, Experiment]:
    """The experiments of a commissioning directory that can be fitted or validated on
    (``STEPS`` present and complete), by step; IdentifyError for a directory that is not a
    commissioning's, was recorded against another config, has nothing to fit, or whose
    excite step is not usable (a limit, truncated, another rig). A verify step that
    stopped at a limit is left out (``skipped``: step -> why), not refused: the fit
    stands on excite alone."""
    if not directory.is_dir():
        raise IdentifyError(f"{directory}: no such directory")
    summary = directory / "commission.json"
    if not summary.exists():
        raise IdentifyError(f"{directory}: not a commissioning's directory (no "
                            "commission.json: run ddhcd commission --out DIR)")
    report = _json(summary)
    fp = report.get("config_fingerprint")
    if fp != params.fingerprint():
        raise IdentifyError(
            f"{directory}: recorded against another config (fingerprint {fp}, this one's "
            f"{params.fingerprint()}): identify with the --config the commissioning ran "
            "with")
    out: dict[str, Experiment] = {}
    for step in STEPS:
        blf, js = directory / f"{step}.blf", directory / f"{step}.json"
        if not js.exists() or not blf.exists():
            if step == "excite":
                raise IdentifyError(
                    f"{directory}: nothing to fit: no excite step ({blf.name} and "
                    f"{js.name}; run ddhcd commission --steps excite)")
            continue
        res = _json(js)
        if res.get("trip") and step != "excite":
            if skipped is not None:
                skipped[step] = f"stopped at a limit ({res['trip']})"
            continue
        if res.get("trip"):
            raise IdentifyError(
                f"{js}: the {step} experiment stopped at a limit ({res['trip']}): it is not "
                f"fitted; run the step again within the limits")
        if "first_sample" not in res or "samples" not in res:
            raise IdentifyError(f"{js}: says neither where the {step} experiment began nor "
                                "how long it ran (first_sample, samples)")
        ex = read_experiment(blf, step, int(res["first_sample"]), int(res["samples"]))
        rpm = params.ddm.speed_rpm
        if not abs(ex.shaft_rpm - rpm) <= 0.02 * rpm:
            raise IdentifyError(f"{blf}: a recording of another rig: its shaft at "
                                f"{ex.shaft_rpm:.0f} rpm, the config's {rpm:.0f} rpm")
        out[step] = ex
    return out
