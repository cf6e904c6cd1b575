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
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import can
import cantools

from ddhcd_rt.core.errors import FrameError
from ddhcd_rt.core.timing import MODE_NAMES

__all__ = ["Codec", "FrameError", "AliveCounters", "E2EReceiver", "REJECT_CLASSES",
           "bus_load", "STATE", "REASON", "RIG_STATE", "MODE_WIRE", "WIRE_MODE",
           "CTRL_INFO", "RIG_INFO", "GAIN_REQ", "GAIN_RESP", "REJECT_SIGNALS",
           "reject_group"]

# ids (also in the DBC; checked by a test)
VALVE_CMD, SHAFT, PRESSURE, POSITION, ACCUMULATOR = 0x080, 0x100, 0x101, 0x102, 0x110
CTRL_STATUS, RIG_STATUS, GAIN_REQ, GAIN_RESP = 0x200, 0x201, 0x700, 0x708
CTRL_INFO, RIG_INFO, CTRL_LOG = 0x210, 0x211, 0x212
RIG_TO_CTRL = (SHAFT, PRESSURE, POSITION, ACCUMULATOR, RIG_STATUS)
CTRL_TO_RIG = (VALVE_CMD, CTRL_STATUS)
# the control loop's receive filter; on SocketCAN and udp_multicast the gain service has a
# socket of its own for GAIN_REQ, so a flood on that id never reaches the loop's socket (the
# kernel filters); elsewhere the loop passes GAIN_REQ on to it
# (runtime.gain_server.loop_receive_ids)
CTRL_RECEIVES = RIG_TO_CTRL
STATUS_FRAMES = (CTRL_STATUS, RIG_STATUS, CTRL_INFO, RIG_INFO)
LOG_FRAMES = (CTRL_LOG,)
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
def signal_step(frame_id: int, signal: str) -> float:
    """The step of one signal's physical value (its DBC scale, in the DBC's unit)."""
    return float(database().get_message_by_frame_id(frame_id).get_signal_by_name(
        signal).scale)


#: the steps of the measurements on the wire, SI (the DBC says bar and mm)
PRESSURE_LSB_PA = signal_step(PRESSURE, "PressurePiston") * 1e5
POSITION_LSB_M = signal_step(POSITION, "Position") * 1e-3

STATE = value_table(CTRL_STATUS, "State")          # INIT READY RUN HOLD FAULT
REASON = value_table(CTRL_STATUS, "Reason")        # why the controller is in its state
RIG_STATE = value_table(RIG_STATUS, "State")       # INIT RUN NO_COMMANDS
# the controller's states and reasons as enums of those tables (names and numbers the
# DBC's: State.RUN == 2, Reason.e2e_error == 4)
State = enum.IntEnum("State", STATE)
Reason = enum.IntEnum("Reason", REASON)
MODE_WIRE = {mode: value_table(VALVE_CMD, "ModePiston0")[name]  # IDLE, PUMP, MOTOR -> wire
             for mode, name in MODE_NAMES.items()}
SOURCE = value_table(POSITION, "AppliedSource")    # fresh planned idled none: what the rig
#                                                    applied at a sample, from where
SOURCE_NAME = {v: k for k, v in SOURCE.items()}
PLAN_MAX = sum(1 for s in database().get_message_by_frame_id(VALVE_CMD).signals
               if s.name.startswith("ModePiston"))   # modes a command carries per bank (8)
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

    max_plan: int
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
        max_plan=PLAN_MAX,
        max_speed_rpm=float(sig("SHAFT", "ShaftSpeed").maximum),
        max_position_m=float(sig("POSITION", "Position").maximum) * 1e-3,
        max_pressure_pa=float(min(sig("PRESSURE", "PressurePiston").maximum,
                                  sig("PRESSURE", "PressureRod").maximum)) * 1e5,
        max_sample_period_s=min(status_cycles) * 1e-3)


@dataclass(slots=True)
class Decoded:
    frame_id: int
    name: str
    counter: int
    signals: dict[str, Any]
    timestamp: float


def _crc8h2f_table() -> tuple[int, ...]:
    """CRC8H2F (AUTOSAR: polynomial 0x2F, MSB first) of each byte value, for a table CRC."""
    table = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ 0x2F) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


_CRC_TABLE = _crc8h2f_table()


def profile2_crc(data: bytes, data_id: int) -> int:
    """AUTOSAR E2E profile 2 CRC of a frame: CRC8H2F (start 0xFF, final XOR 0xFF) over
    bytes 1..n-1 and the DataID. Table-driven; equal to cantools'
    ``compute_profile2_crc`` (a hypothesis test checks every frame of the DBC)."""
    t = _CRC_TABLE
    crc = 0xFF
    for b in data[1:]:
        crc = t[crc ^ b]
    return t[crc ^ data_id] ^ 0xFF


def _conversion_expr(s: Any, name: str, consts: dict[str, Any]) -> str:
    """The expression cantools' ``numeric_scaled_to_raw`` of signal ``s`` evaluates, on the
    value ``v``, as source (constants by repr, which round-trips a float exactly); any
    other conversion is cantools' own method, called."""
    conv = s.conversion
    conv = getattr(conv, "_conversion", conv)  # a value table wraps the linear conversion
    kind = type(conv).__name__
    if kind == "IdentityConversion" and not conv.is_float:
        return "round(v)"
    if kind == "LinearConversion" and not conv.is_float:
        return f"round((v - {conv.offset!r}) / {conv.scale!r})"
    consts[f"conv_{name}"] = conv.numeric_scaled_to_raw
    return f"conv_{name}(v)"


class _Compiled:
    """One message's signals compiled to Python at start, from the cantools database:
    ``pack(signals) -> int`` (the little-endian payload word, with cantools' rounding and
    range checks) and ``unpack(word) -> signals`` (with the DBC range check of a receiver),
    each a straight line of shifts and masks with the DBC's numbers as constants (as
    cantools compiles a message to bitstruct). For messages without multiplexing, every
    signal little-endian and an integer on the wire: every frame a node decides with."""

    def __init__(self, m: Any) -> None:
        self.name, self.length = m.name, m.length
        self.names = frozenset(s.name for s in m.signals)
        self.start = {s.name: s.start for s in m.signals}   # bit positions, for valve_cmd
        consts: dict[str, Any] = {"EncodeError": cantools.database.EncodeError,
                                  "FrameError": FrameError, "NAMES": self.names,
                                  "keys_error": self._keys_error}
        enc = ["def pack(sig):", "    if sig.keys() != NAMES:", "        keys_error(sig)",
               "    word = 0"]
        dec = ["def unpack(word):"]
        for i, sg in enumerate(m.signals):
            n, mask = sg.name, (1 << sg.length) - 1
            lo, hi, tol = sg.minimum, sg.maximum, abs(sg.scale) * 1e-6
            # the error texts as constants: str.format at the time of the error
            consts[f"not_num_{i}"] = f"{m.name}.{n}: {{!r}} is not a number"
            consts[f"range_{i}"] = (f"Expected signal {n!r} value in [{lo}, {hi}] in "
                                    f"message {m.name!r}, but got {{}}.")
            consts[f"outside_{i}"] = f"{m.name}.{n} = {{}} outside [{lo}, {hi}]"
            enc += [f"    v = sig[{n!r}]",
                    "    if not isinstance(v, (int, float)):",
                    f"        raise EncodeError(not_num_{i}.format(v))",
                    f"    raw = {_conversion_expr(sg, n, consts)}"]
            checks = []
            if lo is not None:
                checks.append(f"v < {lo - tol!r}")
            if hi is not None:
                checks.append(f"v > {hi + tol!r}")
            if checks:
                cond = " or ".join(checks)
                if sg.choices:  # a value of the table: cantools checks no range
                    consts[f"choices_{i}"] = frozenset(sg.choices)
                    cond = f"raw not in choices_{i} and ({cond})"
                enc += [f"    if {cond}:", f"        raise EncodeError(range_{i}.format(v))"]
            # the raw value must fit its field (a DBC maximum written as a float can
            # exceed it: 2**64 for a 64-bit signal); cantools refuses it too
            rlo, rhi = ((-(1 << (sg.length - 1)), (1 << (sg.length - 1)) - 1) if sg.is_signed
                        else (0, mask))
            consts[f"field_{i}"] = f"{m.name}.{n}: raw value {{}} does not fit {sg.length} bits"
            enc += [f"    if not {rlo} <= raw <= {rhi}:",
                    f"        raise EncodeError(field_{i}.format(raw))",
                    f"    word |= (raw & {mask}) << {sg.start}"]
            dec.append(f"    r = (word >> {sg.start}) & {mask}")
            if sg.is_signed:
                dec += [f"    if r >> {sg.length - 1}:", f"        r -= {1 << sg.length}"]
            integer = sg.scale == 1 and sg.offset == 0 and isinstance(sg.scale, int)
            dec.append(f"    v{i} = r" if integer else
                       f"    v{i} = r * {sg.scale!r} + {sg.offset!r}")
            if lo is not None and hi is not None:
                dec += [f"    if not ({lo - 1e-9!r} <= v{i} <= {hi + 1e-9!r}):",
                        f"        raise FrameError('decode_error', outside_{i}.format(v{i}))"]
        enc.append("    return word")
        dec.append("    return {" + ", ".join(f"{sg.name!r}: v{i}"
                                             for i, sg in enumerate(m.signals)) + "}")
        code = "\n".join(enc) + "\n\n" + "\n".join(dec) + "\n"
        exec(compile(code, f"<ddhcd codec: {m.name}>", "exec"), consts)  # noqa: S102
        self.source = code
        self.pack = consts["pack"]
        self.unpack = consts["unpack"]

    def _keys_error(self, sig: dict[str, Any]) -> None:
        missing, extra = self.names - sig.keys(), sig.keys() - self.names
        raise cantools.database.EncodeError(
            f"{self.name}: signals {sorted(missing)} missing, {sorted(extra)} unknown")


def _compilable(m: Any) -> bool:
    return not m.is_multiplexed() and all(s.byte_order == "little_endian" and not s.is_float
                                          for s in m.signals)


class Codec:
    """Strict encoder/decoder of the ddhcd frames, with E2E CRC.

    The frames a node decides with go through a fast path compiled from the DBC at start
    (a shift and a mask per signal, a table CRC); the multiplexed INFO frames and the
    ISO-TP frames through cantools. Both are strict in the same way: an out-of-range value
    is an error on encode and a rejected frame (``decode_error``) on decode, and the fast
    path gives cantools' values to the bit (``tests/unit/test_protocol.py``)."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.db = (cantools.database.load_file(str(path), strict=True) if path
                   else database())
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self.e2e_ids = {m.frame_id for m in self.db.messages
                        if any(s.name == "E2E_CRC" for s in m.signals)}
        self._fast = {m.frame_id: _Compiled(m) for m in self.db.messages if _compilable(m)}
        cmd = self._fast[VALVE_CMD]
        if cmd.start["E2E_CRC"] != 0:
            raise ValueError("DBC: VALVE_CMD's E2E_CRC must be its first byte (profile 2)")
        self._cmd_len = cmd.length
        self._cmd_bits = (cmd.start["PlanLength"], cmd.start["Sample"],
                          cmd.start["E2E_Counter"],
                          tuple(cmd.start[f"ModePiston{j}"] for j in range(PLAN_MAX)),
                          tuple(cmd.start[f"ModeRod{j}"] for j in range(PLAN_MAX)))

    @property
    def compiled_ids(self) -> frozenset[int]:
        """The frames that go through the compiled fast path."""
        return frozenset(self._fast)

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

    def info_groups(self, frame_id: int) -> int:
        """How many multiplexed groups an INFO frame has (its Mux signal's range + 1)."""
        return int(self._by_id[frame_id].get_signal_by_name("Mux").maximum) + 1

    # -- encode ----------------------------------------------------------------------------
    def encode(self, frame_id: int, signals: dict[str, Any], counter: int = 0) -> can.Message:
        """Encode with strict range checks (an out-of-range value raises), then fill the
        E2E counter and CRC."""
        sig = dict(signals)
        e2e = frame_id in self.e2e_ids
        if e2e:
            sig["E2E_Counter"] = counter & 0xF
            sig["E2E_CRC"] = 0
        lay = self._fast.get(frame_id)
        if lay is not None:
            data = bytearray(lay.pack(sig).to_bytes(lay.length, "little"))
        else:
            data = bytearray(self._by_id[frame_id].encode(sig, scaling=True, strict=True))
        if e2e:
            data[0] = profile2_crc(data, data_id(frame_id, counter & 0xF))
        return can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=False,
                           dlc=len(data))

    # -- decode ----------------------------------------------------------------------------
    def decode(self, m: can.Message) -> Decoded:
        """Decode and check one frame; raises FrameError with its class."""
        if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
            raise FrameError("unknown_id", f"not a ddhcd data frame: {m}")
        fid = m.arbitration_id
        msg = self._by_id.get(fid)
        if msg is None:
            raise FrameError("unknown_id", f"id 0x{fid:03x}")
        data = bytes(m.data)
        if len(data) != msg.length:
            raise FrameError("bad_dlc", f"{msg.name}: {len(data)} bytes, expected "
                                        f"{msg.length}")
        counter = data[1] & 0xF
        if fid in self.e2e_ids:
            crc = profile2_crc(data, data_id(fid, counter))
            if crc != data[0]:
                raise FrameError("bad_crc", f"{msg.name}: crc 0x{data[0]:02x}, expected "
                                            f"0x{crc:02x}")
        lay = self._fast.get(fid)
        sig = (lay.unpack(int.from_bytes(data, "little")) if lay is not None
               else self._decode_cantools(msg, data))
        return Decoded(fid, msg.name, counter, sig, float(m.timestamp or 0.0))

    @staticmethod
    def _decode_cantools(msg: Any, data: bytes) -> dict[str, Any]:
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
        return sig

    def saturate(self, frame_id: int, counters: dict[str, float]) -> dict[str, float]:
        """Counters for a status frame, each held at its signal's DBC range: a count that
        outgrew its field reads as the field's maximum, not as an encode error."""
        msg = self._by_id[frame_id]
        return {k: min(max(v, msg.get_signal_by_name(k).minimum),
                       msg.get_signal_by_name(k).maximum) for k, v in counters.items()}

    # -- the frames in SI --------------------------------------------------------------
    def valve_cmd(self, sample: int, modes_piston: Sequence[int], modes_rod: Sequence[int],
                  counter: int) -> can.Message:
        """The command for ``sample`` (entry 0 of each bank: the decision) and the plan for
        the samples after it (entries 1..), modes PUMP/IDLE/MOTOR; at most PLAN_MAX."""
        n = len(modes_piston)
        if not 1 <= n <= PLAN_MAX or len(modes_rod) != n:
            raise ValueError(f"a command carries 1..{PLAN_MAX} modes per bank, got {n}")
        # the hot path of the controller: the word from the compiled layout's bit
        # positions, every value within its field by construction (equal to ``encode``
        # of the same signals: tests/unit/test_protocol.py)
        s_len, s_sample, s_ctr, s_p, s_r = self._cmd_bits
        c = counter & 0xF
        word = (n << s_len) | ((sample & 0xFFFF) << s_sample) | (c << s_ctr)
        try:
            for j in range(n):
                word |= (MODE_WIRE[modes_piston[j]] << s_p[j]) | (MODE_WIRE[modes_rod[j]]
                                                                  << s_r[j])
        except KeyError as exc:
            raise ValueError(f"VALVE_CMD: {exc.args[0]!r} is not a mode") from None
        data = bytearray(word.to_bytes(self._cmd_len, "little"))
        data[0] = profile2_crc(data, DATA_ID_BASE[VALVE_CMD] + c)
        return can.Message(arbitration_id=VALVE_CMD, data=data, is_extended_id=False,
                           dlc=self._cmd_len)

    def ctrl_log(self, sample: int, u_p: float, u_r: float, x_ref_m: float, v_est_m_s: float
                 ) -> can.Message:
        """The monitoring log of the decision for ``sample`` (no E2E: nothing depends on
        it)."""
        return self.encode(CTRL_LOG, {
            "Sample": sample & 0xFFFF, "FractionPiston": max(-1.0, min(1.0, u_p)),
            "FractionRod": max(-1.0, min(1.0, u_r)),
            "PositionRef": min(310.0, max(-10.0, x_ref_m * 1e3)),
            "VelocityEst": min(327.67, max(-327.68, v_est_m_s * 1e3))})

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

    def position(self, sample: int, x_m: float, counter: int,
                 applied: tuple[int, int, str, int] = (0, 0, "none", 0)) -> can.Message:
        """POSITION of ``sample``, with what the rig applied at sample - 1: (mode piston,
        mode rod, source, plan age)."""
        mp, mr, source, age = applied
        return self.encode(POSITION, {"SampleLow": sample & 0xFF,
                                      "Position": min(310.0, max(-10.0, x_m * 1e3)),
                                      "AppliedPiston": MODE_WIRE[mp], "AppliedRod": MODE_WIRE[mr],
                                      "AppliedSource": SOURCE[source],
                                      "AppliedAge": min(age, 15)}, counter)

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


def unwrap_sample(tag: int, near: int) -> int:
    """The full sample number of a 16-bit Sample tag: the one nearest ``near`` (a full
    sample number), within half the tag's range either way."""
    return near + ((tag - near + 0x8000) & 0xFFFF) - 0x8000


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
        self.failed = ""         # the class of the frame ``accept`` just refused ("" if it
        #                          was not counted: a frame for another node)
        self.last_rejected: Decoded | None = None  # the frame a counter check refused

    def accept(self, m: can.Message) -> Decoded | None:
        try:
            if (m.arbitration_id not in self.accept_ids and not m.is_error_frame
                    and m.arbitration_id in self.codec._by_id):
                # our own or the peer's outgoing ids, echoed by some buses: not an error
                raise FrameError("not_for_us", f"0x{m.arbitration_id:03x}")
            self.last_rejected = None
            d = self.codec.decode(m)
            if d.frame_id not in self.accept_ids:
                raise FrameError("not_for_us", d.name)
            if d.frame_id in self.codec.e2e_ids:
                last = self.last_counter.get(d.frame_id)
                self.last_counter[d.frame_id] = d.counter
                if last is not None and d.counter != (last + 1) & 0xF:
                    self.last_rejected = d
                    kind = "counter_repeat" if d.counter == last else "counter_skip"
                    raise FrameError(kind, f"{d.name}: counter {d.counter} after {last}")
        except FrameError as exc:
            if exc.kind != "not_for_us":
                self.rejected[exc.kind] += 1
                self.last_error, self.last_kind = str(exc), exc.kind
                self.failed = exc.kind
            else:
                self.ignored += 1
                self.failed = ""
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


PER_SAMPLE = (*SAMPLE_FRAMES, VALVE_CMD)  # sent once a sample, whatever the speed


def bus_load(codec: Codec, bitrates: tuple[int, ...] = (500_000, 1_000_000),
             sample_period_s: float | None = None) -> dict[str, Any]:
    """Bus load of the cyclic frames of the DBC (GenMsgCycleTime), worst-case stuffing.
    With ``sample_period_s`` (s), of a drive with that sample period: the frames of a
    sample (``PER_SAMPLE``) once a sample, the others every whole number of samples
    nearest their cycle time (``Codec.every_samples``), as the nodes send them."""
    rows = []
    bps = 0.0
    for m in codec.db.messages:
        cycle = m.cycle_time
        if not cycle:
            continue
        if sample_period_s is not None:
            n = 1 if m.frame_id in PER_SAMPLE else codec.every_samples(m.frame_id,
                                                                       sample_period_s)
            cycle = n * sample_period_s * 1e3
        bits = frame_bits_worst_case(m.length, m.is_extended_frame)
        rate = bits * 1000.0 / cycle
        bps += rate
        rows.append({"frame": m.name, "id": f"0x{m.frame_id:03x}", "cycle_ms": cycle,
                     "bits": bits, "bit_s": rate})
    return {"frames": rows, "bits_per_second": bps,
            "load": {str(b): bps / b for b in bitrates}}
