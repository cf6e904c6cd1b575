"""The gain transfer on the wire: ISO-TP (ISO 15765-2, can-isotp) on GAIN_REQ 0x700 (tool
-> controller) and GAIN_RESP 0x708 (controller -> tool), with request/response messages in
the style of UDS (ISO 14229) services. docs/protocol.md, "Gain transfer".

==========================  ==========================================================
request                      positive response
==========================  ==========================================================
27 01                        67 01 SEED(16): a one-time seed for the next write/routine
22 D1 00                     62 D1 00 JSON: active id, source, previous id, counters
22 D1 02                     62 D1 02 ZLIB(JSON): the active gain set (read back)
2E D1 02 MAC(32) ZLIB(JSON)  6E D1 02 ID(12): the set passed every check and is staged
31 01 FF 00 MAC(32)          71 01 FF 00 JSON: staged set active from sample k, persisted
31 01 FF 01 MAC(32)          71 01 FF 01 JSON: the previous set active from sample k
==========================  ==========================================================

A refusal is ``7F SID NRC`` followed by the reason as UTF-8 text (the text is this
project's addition to UDS; tools that do not know it see a standard negative response).

MAC = HMAC-SHA256(key, "ddhcd-gains-v1" | SEED | SID | sub-function/identifier | body):
the key comes from a file only root (or the service's credential) can read, and the seed
is the controller's, used once, so a recorded upload cannot be replayed.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
import zlib
from pathlib import Path
from typing import Any

import isotp

from .protocol import GAIN_REQ, GAIN_RESP

__all__ = ["GAIN_REQ", "GAIN_RESP", "mac", "pack_gains", "unpack_gains", "load_key"]

SID_SECURITY, SID_READ, SID_WRITE, SID_ROUTINE, NEGATIVE = 0x27, 0x22, 0x2E, 0x31, 0x7F
DID_INFO, DID_GAINS = 0xD100, 0xD102
RID_ACTIVATE, RID_ROLLBACK = 0xFF00, 0xFF01
SEED_LEN, MAC_LEN = 16, 32
MAX_GAIN_BYTES = 1 << 20   # decompressed gain document, bytes (the default one is 27 kB)

NRC = {
    "service_not_supported": 0x11,
    "incorrect_length": 0x13,
    "conditions_not_correct": 0x22,
    "request_sequence_error": 0x24,
    "request_out_of_range": 0x31,
    "security_access_denied": 0x33,
    "invalid_key": 0x35,
    "general_programming_failure": 0x72,
}
NRC_NAME = {v: k for k, v in NRC.items()}

# ISO-TP: 8-byte frames padded (the DBC's length), 32-bit lengths for sets over 4 kB; the
# receiver asks for 1 ms between consecutive frames so a transfer adds at most one frame
# per millisecond (about 13 % of a 500 kbit/s bus) to the control traffic.
ISOTP_PARAMS: dict[str, Any] = {
    "stmin": 1, "blocksize": 16, "tx_padding": 0xCC, "tx_data_min_length": 8,
    "max_frame_size": 4 * MAX_GAIN_BYTES, "rx_flowcontrol_timeout": 1000,
    "rx_consecutive_frame_timeout": 1000,
}


def controller_address() -> isotp.Address:
    return isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=GAIN_REQ, txid=GAIN_RESP)


def tool_address() -> isotp.Address:
    return isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=GAIN_RESP, txid=GAIN_REQ)


def mac(key: bytes, seed: bytes, head: bytes, body: bytes = b"") -> bytes:
    """HMAC-SHA256 over the seed, the request head (SID and identifier) and the body."""
    return hmac.new(key, b"ddhcd-gains-v1" + seed + head + body, hashlib.sha256).digest()


def pack_gains(doc: dict[str, Any]) -> bytes:
    return zlib.compress(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode(), 9)


def unpack_gains(blob: bytes) -> bytes:
    """zlib -> JSON bytes, at most MAX_GAIN_BYTES; ValueError says what is wrong."""
    d = zlib.decompressobj()
    try:
        out = d.decompress(blob, MAX_GAIN_BYTES)
    except zlib.error as exc:
        raise ValueError(f"payload is not zlib data ({exc})") from None
    if d.unconsumed_tail:
        raise ValueError(f"payload inflates to more than {MAX_GAIN_BYTES} bytes")
    if not d.eof:
        raise ValueError("payload is truncated (the zlib stream does not end)")
    return out


class KeyFileError(ValueError):
    """A key file that cannot be used; the message says why."""


def load_key(path: str | Path) -> bytes:
    """Read a gain-upload key: hex text of 16..64 bytes, in a regular file that neither
    group nor others can read (the service gets it as a systemd credential)."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise KeyFileError(f"key file {p}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {p}: not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"key file {p}: readable by group or others (mode "
                        f"{stat.S_IMODE(st.st_mode):04o}); chmod 600 it")
    try:
        key = bytes.fromhex(p.read_text().strip())
    except (OSError, ValueError):
        raise KeyFileError(f"key file {p}: not hex text") from None
    if not 16 <= len(key) <= 64:
        raise KeyFileError(f"key file {p}: {len(key)} bytes, need 16..64")
    return key


def write_key(path: str | Path) -> None:
    """Create a new random 32-byte key, mode 0600 (refuses to overwrite)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(os.urandom(32).hex() + "\n")


def negative(sid: int, nrc: str, reason: str) -> bytes:
    return bytes([NEGATIVE, sid, NRC[nrc]]) + reason.encode()


class Refused(RuntimeError):
    """The controller answered with a negative response (or not at all)."""

    def __init__(self, nrc: str, reason: str) -> None:
        super().__init__(f"{reason} [{nrc}]")
        self.nrc, self.reason = nrc, reason


def check_response(req: bytes, resp: bytes | None) -> bytes:
    """The payload of a positive response to ``req``, or raise Refused."""
    if resp is None:
        raise Refused("no_response", "no response from the controller (is it running on "
                                     "this bus?)")
    if len(resp) >= 3 and resp[0] == NEGATIVE and resp[1] == req[0]:
        raise Refused(NRC_NAME.get(resp[2], f"0x{resp[2]:02x}"),
                      resp[3:].decode("utf-8", "replace") or "refused")
    if not resp or resp[0] != req[0] + 0x40:
        raise Refused("bad_response", f"unexpected response {resp[:8].hex()}")
    return bytes(resp[1:])

