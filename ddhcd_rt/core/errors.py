"""One error tree for ddhcd. Every refusal the programs can meet is a :class:`DdhcdError`
with a class that says what was wrong; the CLIs map the class to one line on stderr and
an exit code, in one place (``ddhcd_rt.cli.common.dispatch``):

==================  ====  =====================================================
class               exit  meaning
==================  ====  =====================================================
UsageError          2     a command-line argument that cannot be used
ConfigError         2     a configuration file or value is wrong
BusError            2     the bus cannot be opened as given
GainError           3     a gain set is refused (file, upload, persisted set)
TransferRefused     3     the controller refused a gain request (or nobody answered)
ClusterError        1     a dask cluster unreachable, or a worker's result refused
MissingExtra        4     an optional dependency of this subcommand is not installed
DesignError         5     the control design has no usable (stable) solution
CommissionError     7     a commissioning step refused the rig or ended early
IdentifyError       2     ``ddhcd identify``: the recordings cannot be fitted (named)
==================  ====  =====================================================

``FrameError`` (a received frame is rejected) never reaches a CLI: the nodes count it.
Not an error, and not 0 either: ``ddhcd loopback`` exits 6 when the run worked and missed
a tracking target (``ops.loopback.MISSED_TARGET_EXIT``; 1 when it did not work).
"""

from __future__ import annotations


class DdhcdError(Exception):
    """Base of every error the programs report without a traceback."""

    exit_code = 1
    what = "error"


class UsageError(DdhcdError, ValueError):
    """A command-line argument that cannot be used (a path into a missing directory, a
    file that would be overwritten, ...)."""

    exit_code = 2
    what = "bad argument"


class ConfigError(DdhcdError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""

    exit_code = 2
    what = "bad config"


class BusError(DdhcdError):
    """A bus that cannot be opened as specified (bad spec, unknown interface, no such
    device, no CAN in the kernel)."""

    exit_code = 2
    what = "bus"


class ClusterError(DdhcdError):
    """A dask cluster that cannot be reached, or whose workers returned what is not a
    result (``ddhcd sweep``/``robustness --scheduler``)."""

    exit_code = 1
    what = "cluster"


class GainError(DdhcdError, ValueError):
    """A gain set is refused; the message names the reason."""

    exit_code = 3
    what = "gain set refused"


class TransferRefused(DdhcdError):
    """The controller answered a gain request with a refusal, or not at all."""

    exit_code = 3
    what = "refused"

    def __init__(self, nrc: str, reason: str) -> None:
        super().__init__(f"{reason} [{nrc}]")
        self.nrc, self.reason = nrc, reason


class MissingExtra(DdhcdError):
    """A subcommand needs an optional dependency that is not installed."""

    exit_code = 4
    what = "missing dependency"


class DesignError(DdhcdError):
    """The design cannot be used (for instance: the closed loop is not stable)."""

    exit_code = 5
    what = "design refused"


class CommissionError(DdhcdError):
    """A commissioning step refused the rig (it is not the config's) or ended before its
    end (a limit, a hold of the controller, no rig on the bus); what it recorded stays."""

    exit_code = 7
    what = "commissioning stopped"


class FrameError(DdhcdError, ValueError):
    """A received frame is rejected; ``kind`` is one of ``protocol.REJECT_CLASSES``."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


class IdentifyError(DdhcdError):
    """``ddhcd identify`` cannot use a commissioning's recordings: not a commissioning's
    directory, another rig's or config's, truncated, an experiment that hit a limit,
    nothing to fit (the message names what is missing)."""

    exit_code = 2
    what = "identify"
