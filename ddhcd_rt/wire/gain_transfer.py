"""The gain transfer on the wire: ISO-TP (ISO 15765-2, can-isotp) on GAIN_REQ 0x700 (tool
-> controller) and GAIN_RESP 0x708 (controller -> tool), with request/response messages in
the style of UDS (ISO 14229) services. docs/protocol.md, "Gain transfer".

Every request names its tool and itself: after the service's head (SID and identifier)
come CLIENT(8), a random id a tool keeps for its session, and NONCE(8), new for every
request. Every response echoes both, so a tool takes only the answers to its own requests
(several tools can share the bus), and, when the controller has a key, ends with
RMAC(32) = HMAC-SHA256(key, "ddhcd-gains-v2-resp" | response): a node without the key
cannot answer in the controller's place, and an old answer does not fit a new nonce.

=====================================  ==============================================
request                                positive response (after CLIENT NONCE FLAG)
=====================================  ==============================================
27 01 C N                              67 01 ... SEED(16): a one-time seed for C
22 D1 00 C N                           62 D1 00 ... JSON: active id, source, counters
22 D1 02 C N                           62 D1 02 ... ZLIB(JSON): the active gain set
34 C N MAC(32) SIZE(4) SHA256(32)      74 ... BLOCK(2): C may send SIZE bytes of a set
36 SEQ C N BMAC(16) DATA              76 SEQ ...: block SEQ (1, 2, ..., 255, 0, 1...) kept
37 C N                                 77 ... ID(12): the set (SHA-256 as announced)
                                       passed every check and is staged for C
31 01 FF 00 C N MAC(32) ID(12)         71 01 FF 00 ... JSON: set ID (C's staged) active
31 01 FF 01 C N MAC(32) ID(12)         71 01 FF 01 ... JSON: set ID (the previous) active
31 01 FF 02 C N MAC(32) BANK INDEX     71 01 FF 02 ... JSON: the failed chambers to probe
=====================================  ==============================================

A gain set goes in blocks of at most ``BLOCK_BYTES`` (UDS RequestDownload, TransferData,
RequestTransferExit): each block is a short ISO-TP message with its own MAC, BMAC =
HMAC-SHA256(S, head | C | N | DATA) cut to 16 bytes, under the download's session key S =
HMAC-SHA256(key, "ddhcd-gains-v2-block" | MAC of the accepted download request). A block
that arrives changed (a foreign frame got into it on a shared bus) or that a node without
the key made up is refused, changes nothing, and is sent again, so a stray frame costs one
block, not the upload, and a stranger cannot put a block into another tool's download.
The authenticated download request carries the size and SHA-256 of the whole payload; the
exit checks both.

FLAG is 1 when RMAC follows, else 0. A refusal is ``7F SID NRC C N FLAG`` then the
reason as UTF-8 text (this project's addition to UDS), then RMAC. A request too short to
carry C and N is not answered (counted as malformed).

MAC = HMAC-SHA256(key, "ddhcd-gains-v2" | SEED | head | C | N | body), on the download
request (body: SIZE, SHA256) and the routines (body: the id of the set they make
active, so an activation can only activate what its sender staged, or, for a rollback,
the set it saw as previous). The seed is the one the controller issued to C, used once.
The retest routine (``ddhcd chambers retest``) asks the chamber health monitor to probe
its failed chambers at the next sample (BANK 0 piston, 1 rod, INDEX 0-based; 0xFF: all),
signed as the others (a probe lets a chamber stroke).
The key comes from a file only root (or the service's credential) can read.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
import zlib
from pathlib import Path
from typing import Any, NamedTuple

import isotp

from ddhcd_rt.core.errors import ConfigError
from ddhcd_rt.core.errors import TransferRefused as Refused
from ddhcd_rt.wire.protocol import GAIN_REQ, GAIN_RESP

__all__ = ["GAIN_REQ", "GAIN_RESP", "mac", "pack_gains", "unpack_gains", "load_key"]

SID_SECURITY, SID_READ, SID_ROUTINE, NEGATIVE = 0x27, 0x22, 0x31, 0x7F
SID_DOWNLOAD, SID_TRANSFER, SID_EXIT = 0x34, 0x36, 0x37
DID_INFO, DID_GAINS = 0xD100, 0xD102
RID_ACTIVATE, RID_ROLLBACK, RID_RETEST = 0xFF00, 0xFF01, 0xFF02
ANY = 0xFF   # the retest's BANK or INDEX: all
SEED_LEN, MAC_LEN, CLIENT_LEN, NONCE_LEN, ID_LEN = 16, 32, 8, 8, 12
HEAD_LEN = {SID_SECURITY: 2, SID_READ: 3, SID_DOWNLOAD: 1, SID_TRANSFER: 2, SID_EXIT: 1,
            SID_ROUTINE: 4}
BLOCK_BYTES = 256   # payload bytes per TransferData block: 38 frames, ~40 ms at STmin 1 ms
MAX_GAIN_BYTES = 1 << 20   # decompressed gain document, bytes (the default one is 27 kB)
REQ_LABEL, RESP_LABEL = b"ddhcd-gains-v2", b"ddhcd-gains-v2-resp"
BLOCK_LABEL = b"ddhcd-gains-v2-block"
BLOCK_MAC_LEN = 16   # a block's MAC, cut (128 bits: no forgery in any transfer's life)

NRC = {
    "service_not_supported": 0x11,
    "incorrect_length": 0x13,
    "conditions_not_correct": 0x22,
    "request_sequence_error": 0x24,
    "request_out_of_range": 0x31,
    "security_access_denied": 0x33,
    "invalid_key": 0x35,
    "transfer_data_suspended": 0x71,
    "general_programming_failure": 0x72,
    "wrong_block_sequence_counter": 0x73,
}
NRC_NAME = {v: k for k, v in NRC.items()}

# ISO-TP: 8-byte frames padded (the DBC's length), 32-bit lengths for sets over 4 kB; the
# receiver asks for 1 ms between consecutive frames so a transfer adds at most one frame
# per millisecond (about 13 % of a 500 kbit/s bus) to the control traffic.
ISOTP_PARAMS: dict[str, Any] = {
    "stmin": 1, "blocksize": 16, "tx_padding": 0xCC, "tx_data_min_length": 8,
    "rx_flowcontrol_timeout": 1000, "rx_consecutive_frame_timeout": 1000,
}
#: the longest request (a TransferData block: 36 SEQ, CLIENT, NONCE, BMAC, the block)
#: and the longest answer (a gain set read back, packed): what each side's ISO-TP
#: receiver accepts. A First Frame that announces more is refused at once (overflow)
#: and counted, before any buffer of that size is kept.
MAX_REQUEST_BYTES = 2 + CLIENT_LEN + NONCE_LEN + BLOCK_MAC_LEN + BLOCK_BYTES
MAX_ANSWER_BYTES = 3 + CLIENT_LEN + NONCE_LEN + 1 + MAX_GAIN_BYTES + MAC_LEN
CONTROLLER_ISOTP = {**ISOTP_PARAMS, "max_frame_size": MAX_REQUEST_BYTES}
TOOL_ISOTP = {**ISOTP_PARAMS, "max_frame_size": MAX_ANSWER_BYTES}


def controller_address() -> isotp.Address:
    return isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=GAIN_REQ, txid=GAIN_RESP)


def tool_address() -> isotp.Address:
    return isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=GAIN_RESP, txid=GAIN_REQ)


def mac(key: bytes, seed: bytes, head: bytes, client: bytes, nonce: bytes,
        body: bytes = b"") -> bytes:
    """The MAC of an authenticated request: HMAC-SHA256 over the seed, the head (SID and
    identifier), the client id, the request nonce and the body."""
    return hmac.new(key, REQ_LABEL + seed + head + client + nonce + body,
                    hashlib.sha256).digest()


def block_session(key: bytes, download_mac: bytes) -> bytes:
    """The session key of one download: its blocks' MACs are under it (the download
    request's own MAC, which only a holder of the key could make, names the session)."""
    return hmac.new(key, BLOCK_LABEL + download_mac, hashlib.sha256).digest()


def block_mac(session: bytes, head: bytes, client: bytes, nonce: bytes,
              data: bytes) -> bytes:
    """BMAC of a TransferData block: HMAC-SHA256 under the session key, 16 bytes."""
    return hmac.new(session, head + client + nonce + data,
                    hashlib.sha256).digest()[:BLOCK_MAC_LEN]


def response_mac(key: bytes, resp: bytes) -> bytes:
    """RMAC of a response (everything before it, CLIENT and NONCE included)."""
    return hmac.new(key, RESP_LABEL + resp, hashlib.sha256).digest()


class Request(NamedTuple):
    """A parsed request: the head (SID and identifier), who sent it, and the rest."""

    sid: int
    head: bytes
    client: bytes
    nonce: bytes
    rest: bytes


def parse_request(req: bytes) -> Request | None:
    """Split a request; None if it is too short to be one (no answer is sent)."""
    if not req or req[0] not in HEAD_LEN:
        return None
    n = HEAD_LEN[req[0]]
    if len(req) < n + CLIENT_LEN + NONCE_LEN:
        return None
    c = n + CLIENT_LEN
    return Request(req[0], req[:n], req[n:c], req[c:c + NONCE_LEN], req[c + NONCE_LEN:])


def build_request(head: bytes, client: bytes, nonce: bytes, body: bytes = b"",
                  tag: bytes = b"") -> bytes:
    return head + client + nonce + tag + body


def positive(req: Request, body: bytes, key: bytes | None) -> bytes:
    """The positive response to ``req``: its head with SID + 0x40, C, N, FLAG, body
    [, RMAC]."""
    head = bytes([req.sid + 0x40]) + req.head[1:]
    return _sealed(head + req.client + req.nonce, body, key)


def negative(req: Request, nrc: str, reason: str, key: bytes | None) -> bytes:
    """A refusal of ``req``: 7F SID NRC, C, N, FLAG, the reason [, RMAC]."""
    return _sealed(bytes([NEGATIVE, req.sid, NRC[nrc]]) + req.client + req.nonce,
                   reason.encode(), key)


def _sealed(head: bytes, body: bytes, key: bytes | None) -> bytes:
    if key is None:
        return head + b"\x00" + body
    resp = head + b"\x01" + body
    return resp + response_mac(key, resp)


def announce(payload: bytes) -> bytes:
    """The body of a RequestDownload (34) of ``payload``: its size (4 bytes big-endian)
    and its SHA-256."""
    return len(payload).to_bytes(4, "big") + hashlib.sha256(payload).digest()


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


# a random key of n bytes (16..64) has nearly n distinct byte values (15.5 of 16, 30.2 of
# 32, 56.9 of 64 on average), and fewer than n / 2 with a probability below 1e-12; a key
# with fewer, or one that repeats a shorter block, was typed or derived, not drawn
MIN_DISTINCT_KEY_BYTES = 8


def _repeated_block(key: bytes) -> int | None:
    """The length of the shortest block that ``key`` repeats (twice or more: a key that
    only ends as it began, its last byte its first, repeats nothing), else None."""
    return next((p for p in range(1, len(key) // 2 + 1)
                 if all(key[i] == key[i - p] for i in range(p, len(key)))), None)


class KeyFileError(ConfigError):
    """A key file that cannot be used; the message says why."""

    what = "cannot use the key"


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
    if st.st_uid not in (0, os.geteuid()):
        # another user could have written it, or could rewrite it: the key is only
        # secret while this process's user (or root) alone owns it
        raise KeyFileError(f"key file {p}: owned by uid {st.st_uid}, not by this user "
                           f"(uid {os.geteuid()}) or root")
    if st.st_mode & 0o077:
        raise KeyFileError(f"key file {p}: readable by group or others (mode "
                        f"{stat.S_IMODE(st.st_mode):04o}); chmod 600 it")
    try:
        key = bytes.fromhex(p.read_text().strip())
    except (OSError, ValueError):
        raise KeyFileError(f"key file {p}: not hex text") from None
    if not 16 <= len(key) <= 64:
        raise KeyFileError(f"key file {p}: {len(key)} bytes, need 16..64")
    distinct, block = len(set(key)), _repeated_block(key)
    if distinct < max(MIN_DISTINCT_KEY_BYTES, len(key) // 2) or block is not None:
        why = (f"a block of {block} bytes repeated" if block is not None
               else f"{distinct} distinct byte values in {len(key)}")
        raise KeyFileError(f"key file {p}: {why}: not a random key (make one with ddhcd "
                           "gains keygen)")
    return key


def write_key(path: str | Path) -> None:
    """Create a new random 32-byte key, mode 0600 (refuses to overwrite)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(os.urandom(32).hex() + "\n")


def open_response(req: bytes, resp: bytes | None, key: bytes | None
                  ) -> tuple[bool, bytes] | None:
    """Check that ``resp`` answers ``req`` (same SID, head, client and nonce) and, with a
    key, that its RMAC is right. Returns (positive, body), body without the echo, or None
    when the response is not for this request (another tool's, a stray one).

    Raises TransferRefused when it is for this request but not authentic."""
    r = parse_request(req)
    if resp is None or r is None:
        return None
    if resp[:1] == bytes([NEGATIVE]):
        head, pos = resp[:3], False
        if head[1:2] != bytes([r.sid]):
            return None
    else:
        head, pos = resp[:len(r.head)], True
        if head != bytes([r.sid + 0x40]) + r.head[1:]:
            return None
    n = len(head)
    if resp[n:n + CLIENT_LEN + NONCE_LEN] != r.client + r.nonce:
        return None
    flag_at = n + CLIENT_LEN + NONCE_LEN
    flag = resp[flag_at:flag_at + 1]
    body = resp[flag_at + 1:]
    if flag == b"\x01":
        if len(body) < MAC_LEN:
            raise Refused("bad_response", "response too short for its MAC")
        body, tag = body[:-MAC_LEN], body[-MAC_LEN:]
        if key is not None and not hmac.compare_digest(
                tag, response_mac(key, resp[:-MAC_LEN])):
            raise Refused("not_authentic", "the answer's MAC does not match this key: the "
                                           "controller has another key (wrong --key?), or "
                                           "the answer is not the controller's")
    elif flag == b"\x00":
        if key is not None:
            raise Refused("not_authentic", "the answer is not signed: the controller on "
                                           "this bus has no key, or it is not the controller")
    else:
        raise Refused("bad_response", f"unknown response flag {flag.hex()}")
    if not pos:
        return False, bytes([head[2]]) + body
    return True, body


def check_response(req: bytes, answer: tuple[bool, bytes]) -> bytes:
    """The body of a positive answer to ``req``, or raise TransferRefused with the
    controller's reason."""
    pos, body = answer
    if not pos:
        raise Refused(NRC_NAME.get(body[0], f"0x{body[0]:02x}"),
                      body[1:].decode("utf-8", "replace") or "refused")
    return body


#: the longest a segmented transfer may fall silent between two of its frames (s): a
#: sender keeps the receiver's pace (STmin 1 ms, a flow control every 16 frames, answered
#: at once), so a gap this long means it gave up, or never meant to finish (a node
#: without the key that holds the receiver with a consecutive frame now and then); the
#: guard then lets the next first or single frame begin a new transfer
PACE_S = 0.25


class IsoTpGuard:
    """A filter in front of an ISO-TP receiver (both sides of the gain transfer): while a
    segmented message is being received, frames that cannot belong to it are dropped
    instead of aborting it.

    ISO 15765-2 has a receiver abort on a consecutive frame with the wrong sequence
    number, and restart on a single or first frame; on a shared bus, one foreign node that
    sends such frames (a stray CF every 50 ms) then makes every transfer fail. The guard
    follows the transfer (length from the first frame, sequence numbers) and passes only
    the next expected CF; a SF or FF during a transfer is dropped too, unless the transfer
    has been silent for ``stale_s`` (``PACE_S``: the sender fell behind the pace, gave
    up or never meant to finish). ``now``: the frame's arrival (its receive timestamp),
    so that a reader that was away does not take its own delay for the sender's.
    Flow-control frames always pass.
    A frame that the guard passes but does not belong (a stray CF with the right number)
    corrupts the payload, which the MAC then refuses. ``dropped`` counts what was held
    back."""

    def __init__(self, stale_s: float = PACE_S) -> None:
        self.stale_s = stale_s
        self.remaining = 0       # payload bytes still to come in the transfer in progress
        self.next_sn = 0
        self.t_last = 0.0
        self.dropped = 0

    def admit(self, data: bytes, now: float) -> bool:
        """True if the frame ``data`` is passed to the ISO-TP receiver."""
        if not data:
            self.dropped += 1
            return False
        pci = data[0] >> 4
        if self.remaining > 0 and now - self.t_last > self.stale_s:
            self.remaining = 0   # the transfer died; the receiver has timed it out too
        if pci == 3:             # flow control (for our own transmissions)
            return True
        if self.remaining > 0:
            if pci == 2 and data[0] & 0xF == self.next_sn:
                self.remaining -= len(data) - 1
                self.next_sn = (self.next_sn + 1) & 0xF
                self.t_last = now
                return True
            self.dropped += 1
            return False
        if pci == 1:             # first frame: 12-bit length, or 0 then 32 bits
            size = ((data[0] & 0xF) << 8) | data[1] if len(data) > 1 else 0
            head = 2
            if size == 0 and len(data) >= 6:
                size, head = int.from_bytes(data[2:6], "big"), 6
            self.remaining = size - (len(data) - head)
            self.next_sn = 1
            self.t_last = now
            return True
        if pci == 0:
            return True
        self.dropped += 1        # a CF with no transfer, or an unknown frame type
        return False
