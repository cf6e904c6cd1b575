"""ASAM MDF 4 recordings for a loop that cannot wait: python-can's MF4Writer, batched.

python-can's :class:`can.io.MF4Writer` (through asammdf) appends every frame to the file
with its own ``MDF.extend`` call: ~110 µs a frame here (p99 ~270 µs), which is a sample's
whole compute budget four times over. This writer takes a frame by appending one tuple to
a list (< 1 µs) and hands the batch to the same ``extend`` call, in one go, when the loop
says it has time (:meth:`flush_due`, called after the sample's command is out) or at
:meth:`stop`. The file is the one python-can writes, the same groups and records: any
MF4 reader (python-can's, asammdf's GUI, CANape) opens it.

Error and remote frames (rare) go through python-can's own path, one by one.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

import can
import can.io.mf4
import numpy as np

import ddhcd_rt


def _lift_deferral() -> None:
    """Let asammdf load (ddhcd_rt deferred it) and python-can's MF4 module see it: the
    module is executed again in its own namespace, so the classes python-can already
    handed out (``can.LogReader``'s table) find asammdf too."""
    if ddhcd_rt.ASAMMDF_DEFERRED and sys.modules.get("asammdf", False) is None:
        del sys.modules["asammdf"]
        importlib.reload(can.io.mf4)


_lift_deferral()
from can.io.mf4 import STD_DTYPE, MF4Writer  # noqa: E402  (after the reload)

#: frames kept before a flush is due (~0.4 s of the loop's traffic at 2 ms)
BATCH = 1024


def mf4_available() -> bool:
    """Whether python-can can write MF4 here (asammdf installed)."""
    return can.io.mf4.asammdf is not None


class BatchedMF4Writer(MF4Writer):
    """python-can's MF4 writer with the data frames batched (see the module docstring)."""

    def __init__(self, file: Any, batch: int = BATCH, **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self.batch = batch
        self._rows: list[tuple[float, int, int, int, bytes, bool, bool, bool]] = []

    def on_message_received(self, msg: can.Message) -> None:
        """Keep a data frame for the next flush; error and remote frames are written now."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.flush()  # the file stays in time order
            super().on_message_received(msg)
            return
        self._rows.append((msg.timestamp if msg.timestamp is not None else self.last_timestamp,
                           msg.arbitration_id, int(msg.is_extended_id), int(msg.is_rx),
                           bytes(msg.data), msg.is_fd, msg.bitrate_switch,
                           msg.error_state_indicator))

    def flush_due(self) -> None:
        """Flush if a batch is full: the loop calls this when its sample's work is done."""
        if len(self._rows) >= self.batch:
            self.flush()

    def flush(self) -> None:
        """Write the kept frames to the file's data-frame group, as python-can would."""
        rows, self._rows = self._rows, []
        if not rows:
            return
        n = len(rows)
        rec = np.zeros(n, dtype=STD_DTYPE)
        ts = np.empty(n)
        for i, (t, ident, ide, rx, data, fd, brs, esi) in enumerate(rows):
            self.last_timestamp = max(self.last_timestamp, t)
            ts[i] = t
            r = rec[i]
            r["CAN_DataFrame.ID"] = ident
            r["CAN_DataFrame.IDE"] = ide
            r["CAN_DataFrame.Dir"] = 0 if rx else 1
            r["CAN_DataFrame.DataLength"] = len(data)
            r["CAN_DataFrame.DataBytes"][: len(data)] = np.frombuffer(data, np.uint8)
            if fd:
                r["CAN_DataFrame.DLC"] = can.util.len2dlc(len(data))
                r["CAN_DataFrame.EDL"] = 1
                r["CAN_DataFrame.BRS"] = int(brs)
                r["CAN_DataFrame.ESI"] = int(esi)
            else:
                r["CAN_DataFrame.DLC"] = len(data)
        self._mdf.extend(0, [(ts - self._start_time, None), (rec, None)])

    def stop(self) -> None:
        """Write what is kept, then save and close the file (python-can's stop)."""
        self.flush()
        super().stop()

