"""The wire protocol: the DBC, strict codec, E2E checks, bus load."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP
from ddhcd_rt.wire import protocol as P
from ddhcd_rt.wire.protocol import (
    Codec,
    E2EReceiver,
    FrameError,
    bus_load,
    frame_bits_worst_case,
)

ROOT = Path(__file__).resolve().parents[2]
CODEC = Codec()


def test_packaged_dbc_is_the_repository_dbc():
    assert P.dbc_path().read_bytes() == (ROOT / "dbc" / "ddhcd.dbc").read_bytes()




def _signal_values(msg: cantools.database.Message):
    """A strategy of raw-integer-exact signal values over each signal's whole range."""
    parts = {}
    for s in msg.signals:
        if s.name in ("E2E_CRC", "E2E_Counter"):
            continue
        lo = math.ceil((s.minimum - s.offset) / s.scale - 1e-9)
        hi = math.floor((s.maximum - s.offset) / s.scale + 1e-9)
        hi = min(hi, (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1)
        parts[s.name] = st.integers(lo, hi).map(lambda r, s=s: r * s.scale + s.offset)
    return st.fixed_dictionaries(parts)


@pytest.mark.parametrize("fid", sorted(CODEC.e2e_ids))
@settings(max_examples=150, deadline=None)
@given(data=st.data(), counter=st.integers(0, 15))
def test_every_frame_round_trips(fid, data, counter):
    msg = CODEC.message(fid)
    values = data.draw(_signal_values(msg))
    frame = CODEC.encode(fid, values, counter)
    d = CODEC.decode(frame)
    assert d.counter == counter
    for k, v in values.items():
        assert d.signals[k] == pytest.approx(v, abs=msg.get_signal_by_name(k).scale / 2 + 1e-9)


def _mux_groups(msg: cantools.database.Message):
    groups: dict[int, list] = {}
    for s in msg.signals:
        for v in (s.multiplexer_ids or []):
            groups.setdefault(v, []).append(s)
    return groups


@pytest.mark.parametrize("fid", [P.CTRL_INFO, P.RIG_INFO])
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_multiplexed_info_frames_round_trip_every_group(fid, data):
    msg = CODEC.message(fid)
    groups = _mux_groups(msg)
    assert sorted(groups) == list(range(CODEC.info_groups(fid)))
    mux = data.draw(st.sampled_from(sorted(groups)))
    values = {s.name: data.draw(st.integers(int(s.minimum), int(s.maximum)))
              for s in groups[mux]}
    d = CODEC.decode(CODEC.encode(fid, {"Mux": mux, **values}))
    assert d.signals == {"Mux": mux, **values}


def test_out_of_range_values_are_refused_on_encode():
    with pytest.raises(cantools.database.EncodeError):
        CODEC.encode(P.PRESSURE, {"SampleLow": 1, "PressurePiston": 700.0, "PressureRod": 30.0})
    sig = {"PlanLength": 1, "Sample": 1, **{f"Mode{b}{j}": 0 for b in ("Piston", "Rod")
                                            for j in range(P.PLAN_MAX)}}
    CODEC.encode(P.VALVE_CMD, sig)
    for name, bad in (("PlanLength", 9), ("PlanLength", 0), ("ModeRod3", 3), ("Sample", -1)):
        with pytest.raises(cantools.database.EncodeError, match=name):
            CODEC.encode(P.VALVE_CMD, {**sig, name: bad})
    with pytest.raises(cantools.database.EncodeError, match="missing"):
        CODEC.encode(P.VALVE_CMD, {k: v for k, v in sig.items() if k != "ModeRod3"})
    with pytest.raises(cantools.database.EncodeError, match="does not fit"):
        CODEC.encode(P.GAIN_REQ, {"IsoTpData": 2 ** 64})   # within the DBC's float maximum
    with pytest.raises(ValueError, match="not a mode"):
        CODEC.valve_cmd(1, [5], [0], 0)
    with pytest.raises(ValueError, match="modes per bank"):
        CODEC.valve_cmd(1, [0] * 9, [0] * 9, 0)


def _stream(n, fid=P.PRESSURE):
    return [CODEC.pressure(k, 50e5, 40e5, k & 0xF) for k in range(n)] if fid == P.PRESSURE \
        else None


def test_e2e_detects_and_counts_each_fault_class():
    rx = E2EReceiver(CODEC, (P.PRESSURE, P.SHAFT))
    frames = _stream(6)
    assert rx.accept(frames[0]) is not None and rx.accept(frames[1]) is not None
    # wrong CRC: one bit flipped in the payload
    bad = can.Message(arbitration_id=P.PRESSURE, is_extended_id=False,
                      data=frames[2].data[:4] + bytes([frames[2].data[4] ^ 0x10])
                      + frames[2].data[5:])
    assert rx.accept(bad) is None and rx.rejected["bad_crc"] == 1
    assert rx.accept(frames[2]) is not None
    assert rx.accept(frames[2]) is None and rx.rejected["counter_repeat"] == 1   # repeated
    assert rx.accept(frames[4]) is None and rx.rejected["counter_skip"] == 1     # skipped 3
    assert rx.accept(frames[5]) is not None  # back in sequence after the skip
    # foreign id and wrong DLC
    assert rx.accept(can.Message(arbitration_id=0x123, data=b"\0" * 8,
                                 is_extended_id=False)) is None
    assert rx.accept(can.Message(arbitration_id=P.SHAFT, data=b"\0" * 5,
                                 is_extended_id=False)) is None
    assert rx.rejected["unknown_id"] == 1 and rx.rejected["bad_dlc"] == 1
    assert rx.accepted == 4 and rx.total_rejected == 5


def test_decode_classifies_garbage():
    with pytest.raises(FrameError) as e:
        CODEC.decode(can.Message(arbitration_id=P.VALVE_CMD, data=b"\xff" * 8,
                                 is_extended_id=False))
    assert e.value.kind in ("bad_crc", "decode_error")


def test_bus_load_leaves_room_at_500k():
    assert frame_bits_worst_case(8) == 135  # classic 8-byte standard frame, worst case
    assert frame_bits_worst_case(0) == 55  # 8n + 47 + floor((34 + 8n - 1) / 4)
    bl = bus_load(CODEC)
    assert 0.3 < bl["load"]["500000"] < 0.7
    assert bl["load"]["1000000"] == pytest.approx(bl["load"]["500000"] / 2)


def test_status_counters_saturate_at_their_field():
    big = {"LateCommands": 10**9, "BadCommands": -3}
    d = CODEC.decode(CODEC.encode(P.RIG_INFO, {"Mux": 2, **CODEC.saturate(P.RIG_INFO, big)}))
    assert d.signals["LateCommands"] == (1 << 24) - 1 and d.signals["BadCommands"] == 0
    hb = CODEC.saturate(P.CTRL_STATUS, {"Rejected": 70000, "DeadlineMisses": 12})
    assert hb == {"Rejected": 65535, "DeadlineMisses": 12}
    with pytest.raises(cantools.database.EncodeError):  # encode itself stays strict
        CODEC.encode(P.RIG_INFO, {"Mux": 2, **big})


# -- the fast path against cantools --------------------------------------------------------
FAST = sorted(CODEC.compiled_ids)


def _reference_encode(fid, values, counter):
    """cantools' strict encode and its AUTOSAR E2E profile 2 helper."""
    from cantools.autosar.end_to_end import compute_profile2_crc

    msg = CODEC.message(fid)
    sig = dict(values)
    if fid in CODEC.e2e_ids:
        sig |= {"E2E_Counter": counter, "E2E_CRC": 0}
    data = bytearray(msg.encode(sig, scaling=True, strict=True))
    if fid in CODEC.e2e_ids:
        data[0] = compute_profile2_crc(bytes(data), P.data_id(fid, counter))
    return bytes(data)


def _reference_decode(fid, data):
    """(class, None) of a refused frame, or (None, signals): cantools' decode, its E2E
    check and the receiver's range check."""
    from cantools.autosar.end_to_end import check_profile2_crc

    msg = CODEC.message(fid)
    if fid in CODEC.e2e_ids and not check_profile2_crc(data, P.data_id(fid, data[1] & 0xF)):
        return "bad_crc", None
    sig = msg.decode(data, decode_choices=False, scaling=True)
    for s in msg.signals:
        if not s.minimum - 1e-9 <= sig[s.name] <= s.maximum + 1e-9:
            return "decode_error", None
    return None, sig


def _ours(fid, data):
    try:
        return None, CODEC.decode(can.Message(arbitration_id=fid, data=data,
                                              is_extended_id=False)).signals
    except FrameError as exc:
        return exc.kind, None


def test_the_fast_path_covers_every_frame_a_node_decides_with():
    assert {P.VALVE_CMD, P.SHAFT, P.PRESSURE, P.POSITION, P.ACCUMULATOR, P.CTRL_STATUS,
            P.RIG_STATUS, P.CTRL_LOG} <= set(FAST)


@pytest.mark.parametrize("fid", FAST)
@settings(max_examples=200, deadline=None)
@given(data=st.data(), counter=st.integers(0, 15))
def test_the_fast_encoder_gives_cantools_bytes(fid, data, counter):
    values = data.draw(_signal_values(CODEC.message(fid)))
    assert bytes(CODEC.encode(fid, values, counter).data) == _reference_encode(fid, values,
                                                                              counter)


@settings(max_examples=300, deadline=None)
@given(sample=st.integers(0, 0xFFFF), counter=st.integers(0, 15),
       modes=st.lists(st.tuples(st.sampled_from([IDLE, PUMP, MOTOR]),
                                st.sampled_from([IDLE, PUMP, MOTOR])), min_size=1,
                      max_size=P.PLAN_MAX))
def test_the_valve_command_fast_path_is_the_dbc_encoding(sample, counter, modes):
    mp, mr = [m[0] for m in modes], [m[1] for m in modes]
    sig = {"PlanLength": len(modes), "Sample": sample}
    for j in range(P.PLAN_MAX):
        sig[f"ModePiston{j}"] = P.MODE_WIRE[mp[j]] if j < len(modes) else 0
        sig[f"ModeRod{j}"] = P.MODE_WIRE[mr[j]] if j < len(modes) else 0
    fast = CODEC.valve_cmd(sample, mp, mr, counter)
    assert bytes(fast.data) == _reference_encode(P.VALVE_CMD, sig, counter)
    assert fast.dlc == 8 and fast.arbitration_id == P.VALVE_CMD and not fast.is_extended_id


@pytest.mark.parametrize("fid", FAST)
@settings(max_examples=300, deadline=None)
@given(raw=st.binary(min_size=8, max_size=8), counter=st.integers(0, 15),
       corrupt=st.one_of(st.none(), st.integers(0, 63)))
def test_the_fast_decoder_decides_as_cantools_on_valid_and_corrupt_frames(fid, raw, counter,
                                                                          corrupt):
    """Any payload, made E2E-valid (a CRC over it) and then, perhaps, one bit flipped: the
    fast path accepts it with cantools' values, or refuses it with the same class."""
    length = CODEC.message(fid).length
    data = bytearray(raw[:length])
    if fid in CODEC.e2e_ids:
        data[1] = (data[1] & 0xF0) | counter
        data[0] = P.profile2_crc(data, P.data_id(fid, counter))
    if corrupt is not None:
        data[(corrupt // 8) % length] ^= 1 << (corrupt % 8)
    want_kind, want = _reference_decode(fid, bytes(data))
    got_kind, got = _ours(fid, bytes(data))
    assert got_kind == want_kind
    if want is not None:
        assert got == want
