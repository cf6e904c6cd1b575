"""Run a command under a systemd unit's system-call sandbox without systemd (the test
machines have no systemd as PID 1): its ``SystemCallFilter=`` (groups expanded by
``systemd-analyze syscall-filter``, the same tables systemd uses), ``SystemCallErrorNumber=``,
``RestrictAddressFamilies=`` (as a filter on socket(2)'s family, as systemd installs it),
``NoNewPrivileges=`` and ``MemoryDenyWriteExecute=`` (the kernel's PR_SET_MDWE, which
refuses the same mappings). The filter is built with libseccomp, which systemd uses too.

    python tests/integration/unit_sandbox.py UNIT -- COMMAND [ARGS...]
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import socket
import subprocess
import sys
from functools import cache

SCMP_ACT_ALLOW = 0x7FFF0000
PR_SET_NO_NEW_PRIVS, PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 38, 65, 1
SCMP_CMP_EQ = 4


def scmp_act_errno(e: int) -> int:
    return 0x00050000 | (e & 0xFFFF)


class ScmpArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64),
                ("datum_b", ctypes.c_uint64)]


def unit_settings(path: str) -> dict[str, list[str]]:
    """key -> every value it is given in the [Service] section, in order."""
    out: dict[str, list[str]] = {}
    section = ""
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if line.startswith("["):
                section = line
            elif section == "[Service]" and "=" in line and not line.startswith("#"):
                k, v = line.split("=", 1)
                out.setdefault(k, []).append(v)
    return out


@cache
def group(name: str) -> frozenset[str]:
    """A syscall group (``@system-service``) as system-call names, nested groups expanded."""
    text = subprocess.run(["systemd-analyze", "syscall-filter", name], capture_output=True,
                          text=True, check=True).stdout
    names: set[str] = set()
    for line in text.splitlines()[1:]:
        w = line.strip()
        if not w or w.startswith("#"):
            continue
        names |= group(w) if w.startswith("@") else {w}
    return frozenset(names)


def allowed_syscalls(settings: dict[str, list[str]]) -> set[str]:
    """The allow list of the unit's SystemCallFilter= lines (an allow list first, then
    ``~`` lines that take calls away)."""
    allow: set[str] | None = None
    for v in settings.get("SystemCallFilter", []):
        deny = v.startswith("~")
        items = set()
        for w in v.lstrip("~").split():
            items |= group(w) if w.startswith("@") else {w}
        if deny:
            assert allow is not None, "a deny list before an allow list is not modelled"
            allow -= items
        else:
            allow = items if allow is None else allow | items
    assert allow is not None, "the unit has no SystemCallFilter= allow list"
    return allow


def install(settings: dict[str, list[str]]) -> None:
    """Apply the unit's sandbox to this process (inherited through exec)."""
    libc = ctypes.CDLL(None, use_errno=True)
    lib = ctypes.CDLL(ctypes.util.find_library("seccomp"), use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int,
                                           ctypes.c_uint, ctypes.POINTER(ScmpArgCmp)]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    if settings.get("NoNewPrivileges", ["no"])[-1] == "yes" and \
            libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "PR_SET_NO_NEW_PRIVS")
    if settings.get("MemoryDenyWriteExecute", ["no"])[-1] == "yes" and \
            libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "PR_SET_MDWE (kernel >= 6.3)")
    eno = getattr(errno, settings.get("SystemCallErrorNumber", ["EPERM"])[-1])
    ctx = lib.seccomp_init(scmp_act_errno(eno))
    families = None
    if "RestrictAddressFamilies" in settings:
        families = [getattr(socket, f) for f in settings["RestrictAddressFamilies"][-1].split()]
    for name in sorted(allowed_syscalls(settings)):
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0:
            continue  # not a call of this architecture
        if name == "socket" and families is not None:
            for fam in families:
                cmp = ScmpArgCmp(0, SCMP_CMP_EQ, fam, 0)
                lib.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, nr, 1, ctypes.byref(cmp))
            continue
        if lib.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, nr, 0, None) != 0:
            raise OSError(ctypes.get_errno(), f"seccomp_rule_add {name}")
    if lib.seccomp_load(ctx) != 0:
        raise OSError(ctypes.get_errno(), "seccomp_load")


def main(argv: list[str]) -> None:
    unit, sep, *cmd = argv
    assert sep == "--" and cmd, __doc__
    install(unit_settings(unit))
    os.execvp(cmd[0], cmd)


if __name__ == "__main__":
    main(sys.argv[1:])
