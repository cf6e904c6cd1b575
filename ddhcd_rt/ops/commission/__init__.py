"""Commissioning a rig over CAN (``ddhcd commission``, docs/operations.md "Bringing up a
real rig"): guarded open-loop experiments played by the controller node itself
(``law.ScriptedLaw`` in place of the control law), each recorded and summarised
(``experiment``; the steps in ``steps``, ``conformance`` and ``closed_loop``,
in order by ``run``)."""
