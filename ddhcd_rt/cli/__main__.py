"""``python -m ddhcd_rt.cli``: the ``ddhcd`` command."""

import sys

from ddhcd_rt.cli import main

sys.exit(main())
