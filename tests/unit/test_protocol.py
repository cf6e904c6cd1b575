"""The wire protocol: the DBC, strict codec, E2E checks, bus load."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


def test_dbc_loads_in_cantools_and_dumps_cleanly():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(ROOT / "dbc/ddhcd.dbc")],
                         capture_output=True, text=True, check=True)
    assert "VALVE_CMD" in out.stdout and "Cycle time:     2 ms" in out.stdout
    db = cantools.database.load_file(str(ROOT / "dbc/ddhcd.dbc"), strict=True)
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {"VALVE_CMD": P.VALVE_CMD, "SHAFT": P.SHAFT, "PRESSURE": P.PRESSURE,
                   "POSITION": P.POSITION, "ACCUMULATOR": P.ACCUMULATOR,
                   "CTRL_STATUS": P.CTRL_STATUS, "RIG_STATUS": P.RIG_STATUS,
                   "GAIN_REQ": P.GAIN_REQ, "GAIN_RESP": P.GAIN_RESP,
                   "CTRL_INFO": P.CTRL_INFO, "RIG_INFO": P.RIG_INFO}
    # every frame a decision depends on is E2E protected
    for fid in (P.VALVE_CMD, P.SHAFT, P.PRESSURE, P.POSITION):
        assert fid in CODEC.e2e_ids


def _signal_values(msg: cantools.database.Message):
    """A strategy of raw-integer-exact signal values over each signal's whole range."""
    parts = {}
    for s in msg.signals:
        if s.name in ("E2E_CRC", "E2E_Counter") or s.length > 32:
            continue
        lo = math.ceil((s.minimum - s.offset) / s.scale - 1e-9)
        hi = math.floor((s.maximum - s.offset) / s.scale + 1e-9)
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
    assert sorted(groups) == list(range(P.INFO_GROUPS))
    mux = data.draw(st.sampled_from(sorted(groups)))
    values = {s.name: data.draw(st.integers(int(s.minimum), int(s.maximum)))
              for s in groups[mux]}
    d = CODEC.decode(CODEC.encode(fid, {"Mux": mux, **values}))
    assert d.signals == {"Mux": mux, **values}


def test_out_of_range_values_are_refused_on_encode():
    with pytest.raises(cantools.database.EncodeError):
        CODEC.encode(P.PRESSURE, {"SampleLow": 1, "PressurePiston": 700.0, "PressureRod": 30.0})
    with pytest.raises(cantools.database.EncodeError):
        CODEC.encode(P.VALVE_CMD, {"Sample": 1, "ChamberPiston": 25, "ModePiston": 0,
                                   "ChamberRod": 0, "ModeRod": 0, "FractionPiston": 0,
                                   "FractionRod": 0})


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
