"""Open-loop runs of the rig and the plant benchmark (no controller, no CAN)."""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from plant_emulator import kernel as K
from plant_emulator.model import IDLE, MOTOR, PUMP, Plant

MODES = {"pump": PUMP, "idle": IDLE, "motor": MOTOR}
SEQUENCE_REVOLUTIONS = 8   # chamber 1's decisions the open-loop plot traces


class EvenSpread:
    """Spread a fraction F of the sample decisions evenly in time (first-order
    accumulator): over any n samples, the active count is within 1 of F*n."""

    def __init__(self, fraction: float) -> None:
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must lie in [0, 1], got {fraction}")
        self.fraction = fraction
        self._acc = 0.0

    def __call__(self) -> bool:
        self._acc += self.fraction
        if self._acc >= 1.0 - 1e-12:
            self._acc -= 1.0
            return True
        return False


@dataclass
class OpenLoopResult:
    duration_s: float
    totals: dict[str, float]
    final: dict[str, float]
    samples: np.ndarray  # per sample: t, x, v, p_p, p_r
    hold: dict[str, float] | None = None   # the all-idle hold after the run (``hold_s``)
    hold_samples: np.ndarray | None = None   # the hold's samples, as ``samples``
    #: what the piston bank's chamber 1 was told, one entry a revolution ("pump",
    #: "motor" or "idle"), for the first ``SEQUENCE_REVOLUTIONS`` of the run
    chamber_sequence: tuple[str, ...] = ()

    def summary(self) -> dict[str, float]:
        d = self.duration_s
        t = self.totals
        return {
            **(self.hold or {}),
            "duration_s": d,
            "mean_flow_piston_m3s": t["volume_piston_bank_m3"] / d,
            "mean_flow_rod_m3s": t["volume_rod_bank_m3"] / d,
            "final_position_m": self.final["position_m"],
            "final_velocity_m_s": self.final["velocity_m_s"],
            "final_pressure_piston_pa": self.final["pressure_piston_pa"],
            "final_pressure_rod_pa": self.final["pressure_rod_pa"],
            "shaft_energy_j": t["shaft_energy_j"],
            "hydraulic_energy_j": t["hydraulic_energy_j"],
            "valve_loss_j": t["valve_loss_j"],
            "friction_loss_j": t["friction_loss_j"],
            "accumulator_line_loss_j": t["accumulator_line_loss_j"],
            "relief_volume_m3": t["relief_volume_m3"],
            "pump_strokes": t["pump_strokes"],
            "motor_strokes": t["motor_strokes"],
            "max_overshoot_bar": t["max_overshoot_bar"],
            **{k: t[k] for k in ("low_pressure_supply_j", *Plant.LOSS_TERMS,
                                 *Plant.STORED_TERMS, "balance_residual_j",
                                 "balance_residual")},
        }


def run_openloop(params: Params, piston: str, rod: str, fraction: float, duration_s: float,
                 plant: Plant | None = None, hold_s: float | None = None) -> OpenLoopResult:
    """Run the rig with a fraction of each bank's decisions in the given mode; then, with
    ``hold_s``, that long with every chamber idle (the digital valves hold the oil: the
    load should stand), and report how fast the piston still moves at its end.

    The totals and ``duration_s`` are those of the driven run; the hold adds
    ``hold_s``, ``creep_m_s`` (mean piston speed over the last second of the hold, or the
    whole of a shorter one), ``hold_travel_m`` and ``hold_strokes`` (pump and motor
    strokes started from one revolution into it, when those latched before it have
    begun: none may be)."""
    pl = plant or Plant(params)
    n = max(1, round(duration_s / pl.sample_period_s))
    spread = EvenSpread(fraction)
    mp, mr = MODES[piston], MODES[rod]
    rec = np.empty((n, 5))
    slot = pl.pump_slot if mp == PUMP else pl.motor_slot
    seq: list[str] = []
    for k in range(n):
        on = spread()
        kk = pl.sample + 1
        if mp != IDLE and slot(kk) == 0 and len(seq) < SEQUENCE_REVOLUTIONS:
            seq.append(piston if on else "idle")   # chamber 1's decision this revolution
        elif mp == IDLE and kk % pl.n == 0 and len(seq) < SEQUENCE_REVOLUTIONS:
            seq.append("idle")
        pl.apply_sample_decisions(kk, mp if on else IDLE, mr if on else IDLE)
        pl.advance_samples(1)
        m = pl.mech
        rec[k] = (pl.time_s, m[K.X], m[K.V], m[K.PP], m[K.PR])
    meas = pl.measure()
    final = {"position_m": meas.position_m, "velocity_m_s": meas.velocity_m_s,
             "pressure_piston_pa": meas.pressure_piston_pa,
             "pressure_rod_pa": meas.pressure_rod_pa}
    totals = pl.totals()
    hold = None
    if hold_s:
        nh = max(1, round(hold_s / pl.sample_period_s))
        last = min(nh, max(1, round(1.0 / pl.sample_period_s)))
        x0 = pl.mech[K.X]
        xs = np.empty(nh)
        hold_rec = np.empty((nh, 5))
        strokes0 = None
        for k in range(nh):
            if k == min(pl.n, nh - 1):  # one revolution on: the strokes latched before
                t_r = pl.totals()        # the hold have all begun
                strokes0 = t_r["pump_strokes"] + t_r["motor_strokes"]
            pl.apply_sample_decisions(pl.sample + 1, IDLE, IDLE)
            pl.advance_samples(1)
            m = pl.mech
            xs[k] = m[K.X]
            hold_rec[k] = (pl.time_s, m[K.X], m[K.V], m[K.PP], m[K.PR])
        t_h = pl.totals()
        x_before = xs[nh - last - 1] if nh > last else x0
        hold = {"hold_s": nh * pl.sample_period_s,
                "creep_m_s": float(abs(xs[-1] - x_before) / (last * pl.sample_period_s)),
                "hold_travel_m": float(xs[-1] - x0),
                "hold_strokes": t_h["pump_strokes"] + t_h["motor_strokes"] - strokes0}
    return OpenLoopResult(n * pl.sample_period_s, totals, final, rec, hold,
                          hold_rec if hold_s else None, tuple(seq))


def stroke_sequence_trace(params: Params, sequence: tuple[str, ...] = (
        "pump", "idle", "motor", "motor", "pump", "pump", "motor", "idle")) -> np.ndarray:
    """Trace of chamber 1 of the piston bank through a sequence of strokes (the paper's
    Figure 4). Each pump or motor stroke takes that chamber's next decision slot of its
    kind, so "motor, pump" and "pump, motor" are the direct transitions; "idle" is one
    revolution without a decision."""
    pl = Plant(params)
    rows = []

    def run_to(k: int) -> None:
        while pl.sample < k:
            tr = np.zeros((pl.steps_per_sample, K.N_TR))
            pl.advance_steps(pl.steps_per_sample, trace=tr, trace_bank=0, trace_chamber=0)
            rows.append(tr)

    k = pl.sample + 1
    for stroke in sequence:
        if stroke == "idle":
            k += pl.n
            continue
        slot = pl.pump_slot if stroke == "pump" else pl.motor_slot
        while slot(k) != 0:
            k += 1
        run_to(k - 1)
        pl.set_decision(0, 0, PUMP if stroke == "pump" else MOTOR)
        k += 1
    run_to(k + pl.n)
    return np.concatenate(rows)


def alternating_decisions(k: int, period_samples: int = 125) -> tuple[int, int]:
    """All 40 chambers active: extend (piston pumps, rod motors) and retract in turns."""
    return (PUMP, MOTOR) if (k // period_samples) % 2 == 0 else (MOTOR, PUMP)


def bench(params: Params, model_seconds: float = 3.0, reference_seconds: float = 0.2,
          quiet: bool = False, repeats: int = 5) -> dict[str, Any]:
    """Measure the fixed-step plant against wall time (``repeats`` runs of
    ``model_seconds`` on fresh plants: their median, and each) and against the reference
    solver over ``reference_seconds`` (a progress bar on a terminal for the reference's
    run, the long one; none with ``quiet``)."""
    from plant_emulator.stiff_reference import ReferenceSolver

    Plant(params).advance_samples(1)  # load the compiled kernel outside the timing
    factors, walls = [], []
    for _ in range(repeats):
        pl = Plant(params)
        n = round(model_seconds / pl.sample_period_s)
        t0 = time.perf_counter()
        for k in range(n):
            pl.apply_sample_decisions(k + 1, *alternating_decisions(k + 1))
            pl.advance_samples(1)
        walls.append(time.perf_counter() - t0)
        factors.append(n * pl.sample_period_s / walls[-1])
    wall = statistics.median(walls)
    strokes = pl.totals()["pump_strokes"] + pl.totals()["motor_strokes"]
    # the same short run through both integrators
    nr = round(reference_seconds / pl.sample_period_s)
    fixed = Plant(params)
    t1 = time.perf_counter()
    for k in range(nr):
        fixed.apply_sample_decisions(k + 1, *alternating_decisions(k + 1))
        fixed.advance_samples(1)
    fixed_wall = time.perf_counter() - t1
    ReferenceSolver(params).run(pl.sample_period_s, alternating_decisions)  # compiled, too
    ref = ReferenceSolver(params)
    from ddhcd_rt.config.args import progress

    bar = progress(None, desc="stiff reference", unit="sample", quiet=quiet, total=nr)
    t2 = time.perf_counter()
    rt = ref.run(nr * pl.sample_period_s, alternating_decisions, progress=bar)
    ref_wall = time.perf_counter() - t2
    if bar is not None:
        bar.close()
    ft = fixed.totals()
    errs = [abs(ft[key] - rt[key]) / abs(rt[key])
            for key in ("volume_piston_bank_m3", "volume_rod_bank_m3")]
    model_ref = nr * pl.sample_period_s
    return {
        "chambers": 2 * pl.n,
        "dt_s": pl.dt,
        "model_seconds": n * pl.sample_period_s,
        "wall_seconds": wall,
        "strokes": strokes,
        "realtime_factor": statistics.median(factors),
        "realtime_factors": factors,
        "reference_model_seconds": model_ref,
        "reference_wall_seconds": ref_wall,
        "reference_realtime_factor": model_ref / ref_wall,
        "fixed_step_realtime_factor_same_run": model_ref / fixed_wall,
        "speedup_vs_reference": ref_wall / fixed_wall,
        "stroke_volume_error": max(errs),
        "stroke_volume_error_piston": errs[0],
        "stroke_volume_error_rod": errs[1],
        "reference_segments": ref.segments,
    }
