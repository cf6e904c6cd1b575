"""The controller PC's default paths, where the service (deploy/) keeps its files; every
command that reads one takes an option to say another. Light: the CLI's parser reads
them for its help."""

from __future__ import annotations

#: the gain-upload key (root-only, 0600): ``ddhcd gains keygen`` writes it, ``gains
#: upload``, ``gains rollback`` and ``chambers retest`` sign with it, ``ddhcd run``
#: checks with it (the service is handed it as the credential ``gain-key``)
DEFAULT_KEY = "/etc/ddhcd/gain.key"

#: ``--key none``: no key at all (a controller then refuses every upload)
NO_KEY = "none"
