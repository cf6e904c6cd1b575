"""ddhcd_rt: the controller of a digital direct hydraulic cylinder drive, over CAN.

One thing happens at import, before python-can is loaded: python-can imports asammdf (and
with it pandas, ~0.5 s and tens of MB) in every process the moment ``import can`` runs,
if asammdf is installed, whether the process writes MF4 or not. A real-time node must not
carry that, so the import is deferred: ``asammdf`` is marked absent until a process asks
for MF4 (:mod:`ddhcd_rt.wire.mf4`, imported by ``--record FILE.mf4`` and by ``ddhcd plot
FILE.mf4``), which lifts the mark and reloads python-can's MF4 module.
"""

import sys

#: True when this package deferred asammdf (python-can not yet loaded, asammdf not asked for)
ASAMMDF_DEFERRED = "can" not in sys.modules and "asammdf" not in sys.modules
if ASAMMDF_DEFERRED:
    sys.modules["asammdf"] = None  # type: ignore[assignment]  # lifted by wire.mf4
