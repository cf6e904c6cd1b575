"""The wire protocol: frames from ``dbc/ddhcd.dbc`` (the single source of truth), strict
encode/decode with cantools, AUTOSAR E2E profile 2 protection, and receive-side checks
that sort every rejected frame into a class and count it.

Physical units on the wire are the DBC's (bar, mm, deg, rpm); this module converts to
and from SI (Pa, m, rad, rad/s) at its boundary.
"""

from __future__ import annotations

import enum
import functools
import math
from collections import Counter
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.autosar.end_to_end import compute_profile2_crc

from ddhcd_rt.core.errors import FrameError
from ddhcd_rt.core.timing import MODE_NAMES

__all__ = ["Codec", "FrameError", "AliveCounters", "E2EReceiver", "REJECT_CLASSES",
           "bus_load", "STATE", "REASON", "RIG_STATE", "MODE_WIRE", "WIRE_MODE",
           "CTRL_INFO", "RIG_INFO", "GAIN_REQ", "GAIN_RESP", "REJECT_SIGNALS",
           "INFO_GROUPS", "reject_group"]

# ids (also in the DBC; checked by a test)
VALVE_CMD, SHAFT, PRESSURE, POSITION, ACCUMULATOR = 0x080, 0x100, 0x101, 0x102, 0x110
CTRL_STATUS, RIG_STATUS, GAIN_REQ, GAIN_RESP = 0x200, 0x201, 0x700, 0x708
CTRL_INFO, RIG_INFO = 0x210, 0x211
RIG_TO_CTRL = (SHAFT, PRESSURE, POSITION, ACCUMULATOR, RIG_STATUS)
CTRL_TO_RIG = (VALVE_CMD, CTRL_STATUS)
# the control loop's receive filter; the gain service has a socket of its own for GAIN_REQ,
# so a flood on that id never reaches the loop's socket (SocketCAN filters in the kernel)
CTRL_RECEIVES = RIG_TO_CTRL
STATUS_FRAMES = (CTRL_STATUS, RIG_STATUS, CTRL_INFO, RIG_INFO)
SAMPLE_FRAMES = (SHAFT, PRESSURE, POSITION)  # a sample is complete with these three



def dbc_path() -> Path:
    return Path(str(resources.files("ddhcd_rt").joinpath("data/ddhcd.dbc")))


@functools.cache
def database() -> cantools.database.Database:
    """The DBC, parsed once per process (strict: overlapping signals are an error)."""
    return cantools.database.load_file(str(dbc_path()), strict=True)


def value_table(frame_id: int, signal: str) -> dict[str, int]:
    """A signal's VAL_ table from the DBC: name -> wire value."""
    sig = database().get_message_by_frame_id(frame_id).get_signal_by_name(signal)
    return {str(name): int(v) for v, name in sig.choices.items()}


# the value tables of the DBC (the single source of truth; nothing here retypes them)
STATE = value_table(CTRL_STATUS, "State")          # INIT READY RUN HOLD FAULT
REASON = value_table(CTRL_STATUS, "Reason")        # why the controller is in its state
RIG_STATE = value_table(RIG_STATUS, "State")       # INIT RUN NO_COMMANDS
# the controller's states and reasons as enums of those tables (names and numbers the
# DBC's: State.RUN == 2, Reason.e2e_error == 4)
State = enum.IntEnum("State", STATE)
Reason = enum.IntEnum("Reason", REASON)
MODE_WIRE = {mode: value_table(VALVE_CMD, "ModePiston")[name]   # IDLE, PUMP, MOTOR -> wire
             for mode, name in MODE_NAMES.items()}
WIRE_MODE = {v: k for k, v in MODE_WIRE.items()}


def _data_id_bases() -> dict[int, int]:
    """E2E DataID list of every protected message: DataID[c] = E2EDataIdBase + c (DBC
    attribute), so each message has 16 DataIDs of its own."""
    out = {}
    for m in database().messages:
        if any(s.name == "E2E_CRC" for s in m.signals):
            attr = m.dbc.attributes.get("E2EDataIdBase") if m.dbc else None
            if attr is None:
                raise ValueError(f"DBC: {m.name} has E2E_CRC but no E2EDataIdBase")
            out[m.frame_id] = int(attr.value)
    return out


DATA_ID_BASE = _data_id_bases()

REJECT_CLASSES = ("unknown_id", "bad_dlc", "bad_crc", "decode_error", "counter_repeat",
                  "counter_skip", "wrong_sample", "stale", "malformed", "not_for_us")
# the classes after which the sample in progress can no longer be trusted (a frame of it
# may be the one that failed): the controller gives it up at once
E2E_FAILURES = frozenset({"bad_crc", "counter_skip", "counter_repeat", "decode_error"})
# rejected frames by class in the INFO frames (multiplexed groups 4-6 of both nodes)
REJECT_SIGNALS = {"unknown_id": "RejUnknownId", "bad_dlc": "RejBadDlc",
                  "bad_crc": "RejBadCrc", "decode_error": "RejDecodeError",
                  "counter_repeat": "RejCounterRepeat", "counter_skip": "RejCounterSkip",
                  "wrong_sample": "RejWrongSample", "stale": "RejStale",
                  "malformed": "RejMalformed"}
INFO_GROUPS = 7


def reject_group(mux: int, rejected: dict[str, int]) -> dict[str, int] | None:
    """The class counters of INFO group ``mux`` (4, 5 or 6), else None."""
    if not 4 <= mux <= 6:
        return None
    names = list(REJECT_SIGNALS.items())[3 * (mux - 4):3 * (mux - 4) + 3]
    return {sig: int(rejected.get(cls, 0)) for cls, sig in names}


def data_id(frame_id: int, counter: int) -> int:
    """E2E profile 2 DataID of a frame at a counter value: E2EDataIdBase + counter."""
    return DATA_ID_BASE[frame_id] + (counter & 0xF)


@dataclass(frozen=True)
class WireLimits:
    """What the DBC's signals can carry (SI units)."""

    max_chambers: int
    max_speed_rpm: float
    max_position_m: float
    max_pressure_pa: float
    max_sample_period_s: float


@functools.cache
def wire_limits() -> WireLimits:
    """The limits of :class:`WireLimits`, read from the DBC (once per process)."""
    db = database()

    def sig(msg: str, name: str) -> Any:
        return db.get_message_by_name(msg).get_signal_by_name(name)

    status_cycles = [m.cycle_time for m in db.messages
                     if m.frame_id in STATUS_FRAMES and m.cycle_time]
    return WireLimits(
        max_chambers=int(min(sig("VALVE_CMD", "ChamberPiston").maximum,
                             sig("VALVE_CMD", "ChamberRod").maximum)) + 1,
        max_speed_rpm=float(sig("SHAFT", "ShaftSpeed").maximum),
        max_position_m=float(sig("POSITION", "Position").maximum) * 1e-3,
        max_pressure_pa=float(min(sig("PRESSURE", "PressurePiston").maximum,
                                  sig("PRESSURE", "PressureRod").maximum)) * 1e5,
        max_sample_period_s=min(status_cycles) * 1e-3)


@dataclass(frozen=True)
class Decoded:
    frame_id: int
    name: str
    counter: int
    signals: dict[str, Any]
    timestamp: float


class Codec:
    """Strict encoder/decoder of the ddhcd frames, with E2E CRC."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.db = (cantools.database.load_file(str(path), strict=True) if path
                   else database())
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self.e2e_ids = {m.frame_id for m in self.db.messages
                        if any(s.name == "E2E_CRC" for s in m.signals)}

    def message(self, frame_id: int) -> cantools.database.Message:
        return self._by_id[frame_id]

    def cycle_s(self, frame_id: int) -> float:
        """The DBC's cycle time of a cyclic frame (GenMsgCycleTime), in s."""
        ms = self._by_id[frame_id].cycle_time
        if not ms:
            raise ValueError(f"{self._by_id[frame_id].name} has no cycle time in the DBC")
        return ms * 1e-3

    def every_samples(self, frame_id: int, sample_period_s: float) -> int:
        """A frame sent once every N samples keeps its DBC cycle time: N (at least 1)."""
        return max(1, round(self.cycle_s(frame_id) / sample_period_s))

    def encode(self, frame_id: int, signals: dict[str, Any], counter: int = 0) -> can.Message:
        """Encode with strict range checks (cantools raises on an out-of-range value), then
        fill the E2E counter and CRC."""
        msg = self._by_id[frame_id]
        sig = dict(signals)
        if frame_id in self.e2e_ids:
            sig["E2E_Counter"] = counter & 0xF
            sig["E2E_CRC"] = 0
        data = bytearray(msg.encode(sig, scaling=True, strict=True))
        if frame_id in self.e2e_ids:
            data[0] = compute_profile2_crc(bytes(data), data_id(frame_id, counter & 0xF))
        return can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=False,
                           dlc=msg.length)

    def decode(self, m: can.Message) -> Decoded:
        """Decode and check one frame; raises FrameError with its class."""
        if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
            raise FrameError("unknown_id", f"not a ddhcd data frame: {m}")
        msg = self._by_id.get(m.arbitration_id)
        if msg is None:
            raise FrameError("unknown_id", f"id 0x{m.arbitration_id:03x}")
        if len(m.data) != msg.length:
            raise FrameError("bad_dlc", f"{msg.name}: {len(m.data)} bytes, expected "
                                        f"{msg.length}")
        data = bytes(m.data)
        counter = data[1] & 0xF
        if m.arbitration_id in self.e2e_ids:
            crc = compute_profile2_crc(data, data_id(m.arbitration_id, counter))
            if crc != data[0]:
                raise FrameError("bad_crc", f"{msg.name}: crc 0x{data[0]:02x}, expected "
                                            f"0x{crc:02x}")
        try:
            sig = msg.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools raises several types on bad payloads
            raise FrameError("decode_error", f"{msg.name}: {exc}") from None
        for s in msg.signals:  # strict on receive too: a value outside the DBC range
            if s.name not in sig:
                continue  # a multiplexed signal of another group
            v = sig[s.name]
            if s.minimum is not None and s.maximum is not None and not (
                    s.minimum - 1e-9 <= v <= s.maximum + 1e-9):
                raise FrameError("decode_error", f"{msg.name}.{s.name} = {v} outside "
                                                 f"[{s.minimum}, {s.maximum}]")
        return Decoded(m.arbitration_id, msg.name, counter, sig, float(m.timestamp or 0.0))

    def saturate(self, frame_id: int, counters: dict[str, float]) -> dict[str, float]:
        """Counters for a status frame, each held at its signal's DBC range: a count that
        outgrew its field reads as the field's maximum, not as an encode error."""
        msg = self._by_id[frame_id]
        return {k: min(max(v, msg.get_signal_by_name(k).minimum),
                       msg.get_signal_by_name(k).maximum) for k, v in counters.items()}

    # -- the frames in SI --------------------------------------------------------------
    def valve_cmd(self, sample: int, chamber_p: int, mode_p: int, chamber_r: int, mode_r: int,
                  u_p: float, u_r: float, counter: int) -> can.Message:
        return self.encode(VALVE_CMD, {
            "Sample": sample & 0xFFFF, "ChamberPiston": chamber_p, "ModePiston": MODE_WIRE[mode_p],
            "ChamberRod": chamber_r, "ModeRod": MODE_WIRE[mode_r],
            "FractionPiston": max(-1.0, min(1.0, u_p)), "FractionRod": max(-1.0, min(1.0, u_r))},
            counter)

    def shaft(self, sample: int, angle_rad: float, speed_rad_s: float, counter: int
              ) -> can.Message:
        deg = round(math.degrees(angle_rad) % 360.0, 2) % 360.0
        return self.encode(SHAFT, {"Sample": sample & 0xFFFF, "ShaftAngle": min(deg, 359.99),
                                   "ShaftSpeed": speed_rad_s * 30.0 / math.pi}, counter)

    def pressure(self, sample: int, p_piston_pa: float, p_rod_pa: float, counter: int
                 ) -> can.Message:
        return self.encode(PRESSURE, {"SampleLow": sample & 0xFF,
                                      "PressurePiston": _clip_bar(p_piston_pa),
                                      "PressureRod": _clip_bar(p_rod_pa)}, counter)

    def position(self, sample: int, x_m: float, counter: int) -> can.Message:
        return self.encode(POSITION, {"SampleLow": sample & 0xFF,
                                      "Position": min(310.0, max(-10.0, x_m * 1e3))}, counter)

    def accumulator(self, sample: int, p_ap: float, p_ar: float, counter: int) -> can.Message:
        return self.encode(ACCUMULATOR, {"SampleLow": sample & 0xFF,
                                         "AccPressurePiston": _clip_bar(p_ap),
                                         "AccPressureRod": _clip_bar(p_ar)}, counter)


def _clip_bar(p_pa: float) -> float:
    """Pa -> bar within the transducer range of the DBC (-1..600 bar)."""
    return min(600.0, max(-1.0, p_pa / 1e5))


class AliveCounters:
    """Send side of E2E: the 4-bit alive counter of each frame a node sends."""

    def __init__(self) -> None:
        self._c: dict[int, int] = {}

    def next(self, frame_id: int) -> int:
        """The counter for this frame's next transmission (0, 1, ..., 15, 0, ...)."""
        c = self._c.get(frame_id, 0)
        self._c[frame_id] = (c + 1) & 0xF
        return c


class E2EReceiver:
    """Receive side of E2E: decodes, checks each frame's counter sequence, and counts every
    rejection by class. ``accept`` returns the decoded frame or None (rejected)."""

    def __init__(self, codec: Codec, accept_ids: tuple[int, ...]) -> None:
        self.codec = codec
        self.accept_ids = set(accept_ids)
        self.last_counter: dict[int, int] = {}
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.ignored = 0   # not_for_us: a DBC frame this node does not take (an echo)
        self.rejected_later = 0  # of the rejections: frames accepted here, refused above
        self.last_error = ""
        self.last_kind = ""      # the class of the last frame rejected by ``accept``

    def accept(self, m: can.Message) -> Decoded | None:
        try:
            if (m.arbitration_id not in self.accept_ids and not m.is_error_frame
                    and m.arbitration_id in self.codec._by_id):
                # our own or the peer's outgoing ids, echoed by some buses: not an error
                raise FrameError("not_for_us", f"0x{m.arbitration_id:03x}")
            d = self.codec.decode(m)
            if d.frame_id not in self.accept_ids:
                raise FrameError("not_for_us", d.name)
            if d.frame_id in self.codec.e2e_ids:
                last = self.last_counter.get(d.frame_id)
                self.last_counter[d.frame_id] = d.counter
                if last is not None and d.counter != (last + 1) & 0xF:
                    kind = "counter_repeat" if d.counter == last else "counter_skip"
                    raise FrameError(kind, f"{d.name}: counter {d.counter} after {last}")
        except FrameError as exc:
            if exc.kind != "not_for_us":
                self.rejected[exc.kind] += 1
                self.last_error, self.last_kind = str(exc), exc.kind
            else:
                self.ignored += 1
            return None
        self.accepted += 1
        return d

    def malformed(self, detail: str) -> None:
        """Count something the bus delivered that is not a frame (bus.MalformedFrame)."""
        self.rejected["malformed"] += 1
        self.last_error, self.last_kind = f"malformed: {detail}", "malformed"

    def reject(self, kind: str, detail: str) -> None:
        """Count a rejection found above the frame level (e.g. a wrong sample)."""
        self.rejected[kind] += 1
        self.rejected_later += 1
        self.last_error = f"{kind}: {detail}"

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Bits of a classic CAN data frame with worst-case bit stuffing.

    Standard frame: SOF, 11-bit id, RTR, IDE, r0, DLC (4), data, CRC (15) = 34 + 8 dlc bits
    are subject to stuffing (at most one stuff bit per 4 after the first), then CRC
    delimiter, ACK slot and delimiter, EOF (7) and the interframe space (3) = 13 bits.
    """
    stuffed = (54 if extended else 34) + 8 * dlc
    return stuffed + (stuffed - 1) // 4 + 13


def bus_load(codec: Codec, bitrates: tuple[int, ...] = (500_000, 1_000_000)
             ) -> dict[str, Any]:
    """Bus load of the cyclic frames of the DBC (GenMsgCycleTime), worst-case stuffing."""
    rows = []
    bps = 0.0
    for m in codec.db.messages:
        cycle = m.cycle_time
        if not cycle:
            continue
        bits = frame_bits_worst_case(m.length, m.is_extended_frame)
        rate = bits * 1000.0 / cycle
        bps += rate
        rows.append({"frame": m.name, "id": f"0x{m.frame_id:03x}", "cycle_ms": cycle,
                     "bits": bits, "bit_s": rate})
    return {"frames": rows, "bits_per_second": bps,
            "load": {str(b): bps / b for b in bitrates}}
