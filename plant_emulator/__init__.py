"""plant_emulator: the DDM test rig in software, on the same CAN frames as the real one."""

import ddhcd_rt  # noqa: F401  (first: it defers python-can's asammdf import, see there)
