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


def plot_openloop(path: str, trace: np.ndarray, res: Any, params: Any) -> None:
    """Figure-4-style chamber trace (top three panels) and the cylinder response."""
    plt = _plt()
    fig, ax = plt.subplots(5, 1, figsize=(10, 12), sharex=False)
    t = trace[:, K.TR_T] * 1e3
    ax[0].plot(t, trace[:, K.TR_P] / 1e5, label="chamber")
    ax[0].plot(t, trace[:, K.TR_PMAN] / 1e5, "--", label="high-pressure manifold")
    ax[0].set_ylabel("pressure (bar)")
    ax[0].legend(loc="upper right")
    ax[0].set_title("Piston bank, chamber 1: pump, idle, motor, motor, pump, pump, motor, idle")
    ax[1].plot(t, trace[:, K.TR_XL], label="LPV")
    ax[1].plot(t, trace[:, K.TR_XH], label="HPV")
    ax[1].set_ylabel("poppet (open = 1)")
    ax[1].legend(loc="upper right")
    ax[2].plot(t, -trace[:, K.TR_QH] * 6e4, label="to high side")
    ax[2].plot(t, trace[:, K.TR_QL] * 6e4, label="to low side")
    ax[2].set_ylabel("flow (L/min)")
    ax[2].set_xlabel("time (ms)")
    ax[2].legend(loc="upper right")
    s = res.samples
    ax[3].plot(s[:, 0], s[:, 1] * 1e3)
    ax[3].set_ylabel("position (mm)")
    ax[4].plot(s[:, 0], s[:, 3] / 1e5, label="piston side")
    ax[4].plot(s[:, 0], s[:, 4] / 1e5, label="rod side")
    ax[4].set_ylabel("pressure (bar)")
    ax[4].set_xlabel("time (s)")
    ax[4].legend(loc="upper right")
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
