"""``ddhcd reproduce``: the paper's Figure 11 (singular values with and without the DDM
dynamics), Figures 12 and 13 (closed loop designed without and with them), and a summary
that states each of the paper's claims and whether this run confirms it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ddhcd_rt.config.params import Params
from ddhcd_rt.control.gains import dump, validate
from ddhcd_rt.control.model import build_model
from ddhcd_rt.design.lqr import design
from ddhcd_rt.ops.simulate import plot, simulate


def frequency_responses(params: Params, omega: np.ndarray, timing: str | None = None,
                        accumulators: bool | None = None) -> dict[str, np.ndarray]:
    """Frequency responses (complex, [w, 2, 2]) from the displacement fractions u to
    y = [x, p_r] of the reduced (Eq. 29) and the full (Eq. 28) model, and their singular
    values."""
    out: dict[str, np.ndarray] = {}
    for kind in ("reduced", "full"):
        m = build_model(params, kind, timing, accumulators)
        A, B, C = m.At, m.Bt, m.Ct
        n = A.shape[0]
        G = np.empty((omega.size, 2, 2), dtype=complex)
        for i, w in enumerate(omega):
            z = np.exp(1j * w * m.ts)
            G[i] = C @ np.linalg.solve(z * np.eye(n) - A, B)
        out[kind] = G
        out[f"sigma_{kind}"] = np.linalg.svd(G, compute_uv=False)
    return out


def agreement_frequency(omega: np.ndarray, fr: dict[str, np.ndarray], db: float = 1.0,
                        rel: float = 0.1) -> tuple[float, float]:
    """(w_sv, w_resp): the highest frequency up to which the singular values agree within
    ``db`` dB, and up to which the complex responses agree within ``rel`` (relative norm,
    which also sees phase)."""
    ds = np.abs(20 * np.log10(fr["sigma_full"] / fr["sigma_reduced"])).max(axis=1)
    err = np.linalg.norm(fr["full"] - fr["reduced"], axis=(1, 2)) / np.linalg.norm(
        fr["reduced"], axis=(1, 2))

    def first_fail(bad: np.ndarray) -> float:
        idx = np.nonzero(bad)[0]
        return float(omega[idx[0] - 1]) if idx.size and idx[0] > 0 else (
            float(omega[0]) if idx.size else float(omega[-1]))

    return first_fail(ds > db), first_fail(err > rel)


def plot_sigma(path: Path, omega: np.ndarray, fr: dict[str, np.ndarray], w_sv: float,
               title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for kind, style in (("reduced", "--"), ("full", "-")):
        s = fr[f"sigma_{kind}"]
        lab = "without DDM dynamics" if kind == "reduced" else "with DDM and modulator"
        ax.semilogx(omega, 20 * np.log10(s[:, 0]), style, label=f"$\\bar\\sigma$, {lab}")
        ax.semilogx(omega, 20 * np.log10(s[:, 1]), style, lw=0.8,
                    label=f"$\\underline{{\\sigma}}$, {lab}")
    ax.axvline(w_sv, c="gray", ls=":", label=f"agree within 1 dB up to {w_sv:.1f} rad/s")
    ax.set_xlabel("frequency $\\omega$ (rad/s)")
    ax.set_ylabel("singular value $\\sigma$ (dB)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    fig.savefig(path.with_suffix(".svg"))
    plt.close(fig)


def plot_errors(path: Path, errors: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """The three designs' position errors e = x_A - r on one axis (PNG and SVG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"reduced": "paper's law, without DDM dynamics (Fig. 12)",
              "full": "paper's law, with DDM dynamics (Fig. 13)",
              "servo": "servo form with model-inverse feedforward"}
    fig, ax = plt.subplots(figsize=(9, 4))
    for key, (t, e) in errors.items():
        ax.plot(t, e * 1e3, lw=1.0 if key == "servo" else 0.8, label=labels.get(key, key))
    ax.set_xlabel("time $t$ (s)")
    ax.set_ylabel("position error $x_A - r$ (mm)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=9)
    ax.set_title("Position error of the three designs")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    fig.savefig(path.with_suffix(".svg"))
    plt.close(fig)


def reproduce(params: Params, out: Path, duration_s: float = 10.0,
              reference: str = "sine", quiet: bool = False) -> dict[str, Any]:
    """The figures and the summary into ``out``; one progress bar on a terminal for the
    three closed-loop runs (none with ``quiet``)."""
    out.mkdir(parents=True, exist_ok=True)
    ts = params.ddm.sample_period_s
    omega = np.logspace(-1, math.log10(math.pi / ts), 400)
    fr = frequency_responses(params, omega)
    w_sv, w_resp = agreement_frequency(omega, fr)
    fr_paper = frequency_responses(params, omega, "paper", False)
    w_sv_paper, w_resp_paper = agreement_frequency(omega, fr_paper)
    plot_sigma(out / "figure11.png", omega, fr, w_sv,
               "Figure 11: singular values from u to [x_A, p_r] (this rig's design model)")
    plot_sigma(out / "figure11_paper_model.png", omega, fr_paper, w_sv_paper,
               "Figure 11, the paper's model (instantaneous valves, no accumulators)")
    runs: dict[str, dict[str, float]] = {}
    errors: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    from ddhcd_rt.config.args import progress

    n = 3 * round(duration_s / ts)
    bar = progress(None, desc="reproduce", unit="sample", quiet=quiet, total=n)
    for key, kind, tracking, fig, title in (
            ("reduced", "reduced", "paper", "figure12",
             "Figure 12: the paper's law, without the DDM dynamics in the design"),
            ("full", "full", "paper", "figure13",
             "Figure 13: the paper's law, with the DDM dynamics in the design"),
            ("servo", "full", "servo", "servo",
             "Servo form: the same K on the error, model-inverse feedforward")):
        doc = design(params, kind, tracking=tracking)
        dump(doc, out / f"gains_{key}.json")
        g = validate(doc, params.fingerprint(), ts)
        res = simulate(params, g, reference, duration_s, progress=bar or False)
        plot(res, str(out / f"{fig}.png"), f"{title} ({g.n_states} states)")
        runs[key] = dict(res.metrics, states=g.n_states, spectral_radius=doc["spectral_radius"])
        errors[key] = (res.col("t_s"), res.col("position_m") - res.col("reference_m"))
    if bar is not None:
        bar.close()
    plot_errors(out / "errors.png", errors)
    summary = {"agreement_rad_s": {"singular_values_1db": w_sv, "response_10pct": w_resp,
                                   "paper_model_singular_values_1db": w_sv_paper,
                                   "paper_model_response_10pct": w_resp_paper},
               "without_ddm": runs["reduced"], "with_ddm": runs["full"],
               "servo": runs["servo"]}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    (out / "summary.md").write_text(summary_md(params, summary))
    return summary


def summary_md(params: Params, s: dict[str, Any]) -> str:
    a, b = s["without_ddm"], s["with_ddm"]
    c = s.get("servo")
    f = params.reference.frequency_hz
    rows = [
        ("states of the design model", "states", "{:.0f}"),
        ("closed-loop spectral radius", "spectral_radius", "{:.5f}"),
        ("RMS position error (mm)", "rms_position_error_m", "mm"),
        ("max position error (mm)", "max_position_error_m", "mm"),
        ("phase lag (s)", "phase_lag_s", "{:.3f}"),
        ("max rod-pressure error after 1 s (bar)", "max_pressure_error_bar", "{:.2f}"),
        ("RMS rod-pressure error after 1 s (bar)", "rms_pressure_error_bar", "{:.2f}"),
        ("velocity ripple, RMS about a 0.1 s mean (mm/s)", "velocity_ripple_rms_m_s", "mm"),
        ("piston-bank flow ripple / one chamber's peak flow", "flow_ripple_per_chamber_peak",
         "{:.2f}"),
        ("estimator velocity error, RMS (mm/s)", "estimator_velocity_rms_error_m_s", "mm"),
        ("fraction of samples with u saturated", "saturated_fraction", "{:.3f}"),
        ("shaft energy (J)", "shaft_energy_j", "{:.0f}"),
        ("hydraulic energy to the cylinder (J)", "hydraulic_energy_j", "{:.0f}"),
        ("valve losses (J)", "valve_loss_j", "{:.0f}"),
    ]

    def fmt(v: float, how: str) -> str:
        return f"{v * 1e3:.2f}" if how == "mm" else how.format(v)

    lines = ["# Reproduction of the paper's Section 5", "",
             f"Reference: {params.reference.name}, {params.reference.amplitude_m * 1e3:.0f} mm "
             f"about {params.reference.mean_position_m * 1e3:.0f} mm at {f:g} Hz; rod pressure "
             f"{params.control.rod_pressure_reference_pa / 1e5:g} bar; "
             f"{a['duration_s']:.0f} s on the non-linear plant, estimated state.", "",
             "| | without DDM dynamics (Fig. 12) | with DDM dynamics (Fig. 13) | servo form |",
             "| --- | --- | --- | --- |"]
    for label, key, how in rows:
        servo = fmt(c[key], how) if c and key in c else ""
        lines.append(f"| {label} | {fmt(a[key], how)} | {fmt(b[key], how)} | {servo} |")
    ag = s["agreement_rad_s"]
    lag_deg = b["phase_lag_s"] * f * 360
    claims = [
        ("The DDM dynamics may be neglected below about 10 rad/s (Fig. 11).",
         ag["singular_values_1db"] >= 10.0,
         f"singular values agree within 1 dB up to {ag['singular_values_1db']:.1f} rad/s, "
         f"responses within 10 % up to {ag['response_10pct']:.1f} rad/s (the paper's model: "
         f"{ag['paper_model_singular_values_1db']:.1f} / {ag['paper_model_response_10pct']:.1f}"
         " rad/s)"),
        ("The two control structures perform very similarly.",
         abs(a["rms_position_error_m"] - b["rms_position_error_m"])
         <= 0.25 * max(a["rms_position_error_m"], b["rms_position_error_m"]),
         f"RMS position errors {a['rms_position_error_m'] * 1e3:.2f} and "
         f"{b['rms_position_error_m'] * 1e3:.2f} mm"),
        ("Slightly less velocity oscillation with the DDM dynamics in the design.",
         b["velocity_ripple_rms_m_s"] < a["velocity_ripple_rms_m_s"],
         f"velocity ripple {a['velocity_ripple_rms_m_s'] * 1e3:.2f} (without) vs "
         f"{b['velocity_ripple_rms_m_s'] * 1e3:.2f} mm/s (with)"),
        ("A phase shift between reference and response, from conservative tuning.",
         a["phase_lag_s"] > 0.02 and b["phase_lag_s"] > 0.02,
         f"lag {a['phase_lag_s']:.3f} / {b['phase_lag_s']:.3f} s ({lag_deg:.0f} deg at {f:g} Hz)"),
        ("The pressure stays within +-10 bar of its reference.",
         a["max_pressure_error_bar"] <= 10 and b["max_pressure_error_bar"] <= 10,
         f"max error after the first second {a['max_pressure_error_bar']:.1f} / "
         f"{b['max_pressure_error_bar']:.1f} bar"),
        ("The flow fluctuations correspond to the actuation of a single chamber.",
         all(0.5 <= r["flow_ripple_per_chamber_peak"] * 2 * math.sqrt(2) <= 2.0
             for r in (a, b)),
         "peak-to-peak ripple of the piston-bank flow (2 sqrt 2 x its RMS about a 0.1 s "
         "mean) over one chamber's peak flow V_d omega / 2: "
         f"{a['flow_ripple_per_chamber_peak'] * 2 * math.sqrt(2):.2f} / "
         f"{b['flow_ripple_per_chamber_peak'] * 2 * math.sqrt(2):.2f}"),
    ]
    lines += ["", "## The paper's claims", "", "| claim | confirmed | evidence |",
              "| --- | --- | --- |"]
    for text, ok, ev in claims:
        lines.append(f"| {text} | {'yes' if ok else 'no'} | {ev} |")
    if c:
        lines += ["", "## Beyond the paper: the servo form (docs/control.md)", "",
                  f"The same LQR gains acting on the error to the reference's state "
                  f"trajectory, with the model-inverse feedforward: RMS position error "
                  f"{c['rms_position_error_m'] * 1e3:.2f} mm against "
                  f"{b['rms_position_error_m'] * 1e3:.2f} mm "
                  f"({b['rms_position_error_m'] / c['rms_position_error_m']:.0f}x better), "
                  f"lag {c.get('phase_lag_s', float('nan')) * 1e3:.1f} ms against "
                  f"{b.get('phase_lag_s', float('nan')) * 1e3:.0f} ms."]
    lines += ["", "Figures: `figure11.png`, `figure11_paper_model.png`, `figure12.png`, "
              "`figure13.png`, `servo.png`, `errors.png` (each also as .svg); gains: "
              "`gains_reduced.json`, `gains_full.json`, `gains_servo.json`.", ""]
    return "\n".join(lines)
