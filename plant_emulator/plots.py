"""Offline plots of the rig (matplotlib; never imported by a real-time process)."""

from __future__ import annotations

from typing import Any

import numpy as np

from plant_emulator import kernel as K


def _plt() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - depends on the install
        raise SystemExit("plotting needs matplotlib: pip install 'ddhcd[design]'") from None
    return plt


def plot_openloop(path: str, trace: np.ndarray, res: Any, params: Any,
                  asked: str = "", sequence: tuple[str, ...] = (),
                  of_the_run: bool = True) -> None:
    """Figure-4-style trace of the piston bank's chamber 1 through ``sequence`` (top three
    panels: what the run told it, or a sequence asked for, ``of_the_run`` says which) and
    the cylinder's response, with the all-idle hold shaded when there was one; every
    time axis in seconds. ``asked``: the run's options, for the title."""
    plt = _plt()
    fig, ax = plt.subplots(5, 1, figsize=(10, 12), sharex=False)
    t = trace[:, K.TR_T]
    seq = (", ".join(sequence) if sequence else "(no decision)") + (
        " (this run's)" if of_the_run else " (--sequence)")
    ax[0].plot(t, trace[:, K.TR_P] / 1e5, label="chamber")
    ax[0].plot(t, trace[:, K.TR_PMAN] / 1e5, "--", label="high-pressure manifold")
    ax[0].set_ylabel("pressure (bar)")
    ax[0].legend(loc="upper right")
    ax[0].set_title(f"Piston bank, chamber 1, a revolution each: {seq}", fontsize=10)
    ax[1].plot(t, trace[:, K.TR_XL], label="LPV")
    ax[1].plot(t, trace[:, K.TR_XH], label="HPV")
    ax[1].set_ylabel("poppet (open = 1)")
    ax[1].legend(loc="upper right")
    ax[2].plot(t, -trace[:, K.TR_QH] * 6e4, label="to high side")
    ax[2].plot(t, trace[:, K.TR_QL] * 6e4, label="to low side")
    ax[2].set_ylabel("flow (L/min)")
    ax[2].set_xlabel("time $t$ (s)")
    ax[2].legend(loc="upper right")
    s = res.samples
    h = getattr(res, "hold_samples", None)
    if h is not None and len(h):
        s = np.concatenate([s, h])
    ax[3].plot(s[:, 0], s[:, 1] * 1e3, label="position $x_A$")
    ax[3].set_ylabel("$x_A$ (mm)")
    ax[3].set_title(f"The cylinder, the whole run{': ' + asked if asked else ''}",
                    fontsize=10)
    ax[4].plot(s[:, 0], s[:, 3] / 1e5, label="piston side $p_p$")
    ax[4].plot(s[:, 0], s[:, 4] / 1e5, label="rod side $p_r$")
    ax[4].set_ylabel("$p$ (bar)")
    ax[4].set_xlabel("time $t$ (s)")
    if h is not None and len(h):
        creep = (res.hold or {}).get("creep_m_s")
        lab = "every chamber idle (--hold)" + (
            f": creep {creep * 1e6:.2f} um/s" if creep is not None else "")
        for a in (ax[3], ax[4]):
            a.axvspan(h[0, 0] - params.ddm.sample_period_s, h[-1, 0], color="0.85",
                      label=lab)
    for a in ax[3:]:
        a.legend(loc="best", fontsize=9)
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_beta(path: str, params: Any) -> None:
    """beta(p) of the chamber oil and of the cylinder-side oil, with the paper's 25 bar."""
    from ddhcd_rt.core.physics import bulk_modulus

    plt = _plt()
    o = params.oil
    p = np.linspace(-0.9e5, 100e5, 2000)
    fig, ax = plt.subplots(figsize=(7, 4))
    for bf, label in ((params.ddm.bulk_modulus_max_pa, "DDM chambers (β_max 16000 bar)"),
                      (params.cylinder.bulk_modulus_max_pa, "cylinder side (β_max 7500 bar)")):
        b = bulk_modulus(p + o.atmospheric_pressure_pa, bf, o.air_fraction,
                         o.air_reference_pressure_pa, o.air_polytropic_exponent)
        ax.plot(p / 1e5, b / 1e5, label=label)
    ax.axvline(params.control.linearisation_pressure_pa / 1e5, ls="--", c="gray",
               label="linearisation point (25 bar)")
    ax.set_xlabel("gauge pressure (bar)")
    ax.set_ylabel("effective bulk modulus (bar)")
    p0_bar = o.air_reference_pressure_pa / 1e5
    ax.set_title(f"Entrained air {o.air_fraction:.0%} at {p0_bar:g} bar abs")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
