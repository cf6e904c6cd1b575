"""The sample grid shared by the rig and the controller (docs/model.md, "Decisions").

Sample k is the instant k*T_s at which, in each bank, chamber ``motor_slot(k)`` passes the
decision angle phi_m and chamber ``pump_slot(k)`` passes phi_m - pi. Chambers are 0-based.
"""

from __future__ import annotations

PUMP, IDLE, MOTOR = 1, 0, -1
MODE_NAMES = {PUMP: "pump", IDLE: "idle", MOTOR: "motor"}
#: the banks by index: 0 feeds the piston side, 1 the rod side
BANK_NAMES = ("piston", "rod")


def motor_slot(k: int, n_chambers: int) -> int:
    """Chamber at the decision angle phi_m at sample ``k``."""
    return (-k) % n_chambers


def pump_slot(k: int, n_chambers: int) -> int:
    """Chamber at phi_m - pi at sample ``k`` (its pump decision is synchronised to phi_m)."""
    return (-k - n_chambers // 2) % n_chambers


def decision_chamber(k: int, n_chambers: int, mode: int) -> int:
    """The chamber a bank-level decision ``mode`` for sample ``k`` goes to (idle: the motor
    slot, by convention)."""
    return pump_slot(k, n_chambers) if mode == PUMP else motor_slot(k, n_chambers)
