"""Fault injection on the loopback (``ddhcd loopback --fault KIND``): the kinds
(``kinds``, one class each, registered by name), the gateway between the nodes' buses
(``gateway``), the runner and its table (``runner``), a flooding node (``flooder``).
Neither node is changed to be tested."""

from ddhcd_rt.ops.faults.kinds import KINDS, REGISTRY, Fault, FaultKind
from ddhcd_rt.ops.faults.runner import format_table, run_fault

__all__ = ["KINDS", "REGISTRY", "Fault", "FaultKind", "format_table", "run_fault"]
