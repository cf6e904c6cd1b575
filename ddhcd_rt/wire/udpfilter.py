"""A kernel acceptance filter for python-can's ``udp_multicast`` bus: what a CAN
controller's hardware filter (or SocketCAN's ``CAN_RAW_FILTER``) does, for a transport
that has none. Every datagram of a group reaches every socket that joined it, and
python-can unpacks each in Python before it filters by id; a flood of frames for one
node (GAIN_REQ for the gain service) then costs every other node a read and an unpack
each. A classic BPF program on the socket (``SO_ATTACH_FILTER``) drops a datagram whose
id is not one the socket receives before it is queued.

The program reads the id where python-can's ``pack_message`` puts it: a msgpack map
whose first key is ``timestamp`` (a float64) and whose second is ``arbitration_id``, the
id then a msgpack unsigned int (fixint, uint8 or uint16 for a standard id). The layout
is taken from python-can itself at import (``_layout``), not typed in. A datagram of
another layout passes (python-can then unpacks it, and a receiver counts what is not a
frame as ``malformed``), so the filter only ever takes away what Python would have
dropped by id; python-can's own check by id stays behind it.

A socket filter of a UDP socket sees the packet from its UDP header on: the payload
starts at byte 8.
"""

from __future__ import annotations

import ctypes
import socket
import struct
from collections.abc import Iterable
from functools import cache

SO_ATTACH_FILTER = 26  # asm-generic/socket.h
UDP_HEADER = 8

# classic BPF opcodes (linux/filter.h)
LD_W_ABS, LD_H_ABS, LD_B_ABS = 0x20, 0x28, 0x30
JEQ_K, JGT_K, JA = 0x15, 0x25, 0x05
RET_K = 0x06
ACCEPT, DROP = 0xFFFFFFFF, 0

MSGPACK_UINT8, MSGPACK_UINT16 = 0xCC, 0xCD


KEY = b"\xaearbitration_id"  # msgpack fixstr of 14 bytes: the id's key


@cache
def _layout() -> tuple[int, tuple[tuple[int, bytes], ...]]:
    """(offset of the id's msgpack type byte in the payload, the fixed byte runs before
    it as (offset, bytes): the map header, the ``timestamp`` key and its float64 type
    byte; the ``arbitration_id`` key), found by packing a message with python-can's own
    packer; the timestamp's 8 value bytes between them vary."""
    import can
    from can.interfaces.udp_multicast.utils import pack_message

    blob = pack_message(can.Message(timestamp=1.5, arbitration_id=0x7F,
                                    is_extended_id=False, data=b""))
    at = blob.index(KEY) + len(KEY)
    head = blob[:blob.index(b"\xa9timestamp") + 11]  # ... "timestamp", 0xcb
    if blob[at] != 0x7F or head[-1] != 0xCB or at - len(KEY) != len(head) + 8:
        raise ValueError("python-can's udp_multicast packing is not the layout this "
                         "filter reads")
    return at, ((0, head), (at - len(KEY), KEY))


def _match(offset: int, data: bytes) -> list[list[object]]:
    """Load and compare ``data`` at payload ``offset``, in words, then a half, a byte;
    any mismatch jumps to ``accept`` (not a python-can datagram: not ours to drop)."""
    out: list[list[object]] = []
    j = 0
    for size, load in ((4, LD_W_ABS), (2, LD_H_ABS), (1, LD_B_ABS)):
        while len(data) - j >= size:
            out += [[load, 0, 0, UDP_HEADER + offset + j],
                    [JEQ_K, 0, "accept", int.from_bytes(data[j:j + size], "big")]]
            j += size
    return out


def program(ids: Iterable[int]) -> list[tuple[int, int, int, int]]:
    """The filter: (code, jt, jf, k) instructions that accept a python-can datagram whose
    standard id is in ``ids``, drop one with another id, and accept any other datagram."""
    at, runs = _layout()
    wanted = sorted(set(ids))
    if any(not 0 <= i <= 0x7FF for i in wanted):
        raise ValueError(f"standard ids only (0..0x7FF): {wanted}")
    # instructions as [code, jt, jf, k], jumps to names; a name alone marks its place
    code: list[object] = []
    for offset, data in runs:
        code += _match(offset, data)
    code += [[LD_B_ABS, 0, 0, UDP_HEADER + at],           # the id's msgpack type byte
             [JEQ_K, "uint16", 0, MSGPACK_UINT16],
             [JEQ_K, "uint8", 0, MSGPACK_UINT8],
             [JGT_K, "accept", "match", 0x7F]]            # a fixint: the byte is the id
    code += ["uint16", [LD_H_ABS, 0, 0, UDP_HEADER + at + 1], [JA, 0, 0, "match"]]
    code += ["uint8", [LD_B_ABS, 0, 0, UDP_HEADER + at + 1]]
    code += ["match", *([JEQ_K, "accept", 0, i] for i in wanted), [RET_K, 0, 0, DROP]]
    code += ["accept", [RET_K, 0, 0, ACCEPT]]
    return _assemble(code)


def _assemble(code: list) -> list[tuple[int, int, int, int]]:
    """Names to relative jumps (forward only, as classic BPF has them)."""
    labels, n = {}, 0
    for item in code:
        if isinstance(item, str):
            labels[item] = n
        else:
            n += 1
    out: list[tuple[int, int, int, int]] = []
    for item in code:
        if isinstance(item, str):
            continue
        op, jt, jf, k = item
        pc = len(out)

        def rel(target: object, pc: int = pc) -> int:
            if isinstance(target, str):
                d = labels[target] - pc - 1
                if not 0 <= d <= 255:
                    raise ValueError(f"jump to {target} out of reach ({d})")
                return d
            return int(target)  # type: ignore[arg-type]

        if op == JA:
            out.append((op, 0, 0, rel(k)))
        else:
            out.append((op, rel(jt), rel(jf), int(k)))  # type: ignore[arg-type]
    return out


def attach(sock: socket.socket, ids: Iterable[int]) -> None:
    """Attach the filter for ``ids`` to ``sock`` (OSError if the kernel refuses it)."""
    prog = program(ids)
    buf = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in prog))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(buf))
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
