"""The live view's decoding (``ops.live.LiveDecoder``), without a server: what it
publishes for each frame, the per-sample topics, and rejected frames by class."""

from __future__ import annotations

import can
import pytest

from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP
from ddhcd_rt.ops.live import TRACKING_SCHEMA, LiveDecoder, frame_schemas
from ddhcd_rt.wire import protocol as P


def _decoder():
    out: list[tuple[str, dict, int]] = []
    return LiveDecoder(lambda t, m, ns: out.append((t, m, ns))), out


def _stamped(m: can.Message, t: float) -> can.Message:
    m.timestamp = t
    return m


def test_each_frame_is_published_in_dbc_units_with_value_names_and_its_time():
    c = P.Codec()
    dec, out = _decoder()
    dec.feed(_stamped(c.shaft(300, 1.0, 157.0, 0), 10.0))
    dec.feed(_stamped(c.position(300, 0.1234, 0, (MOTOR, PUMP, "planned", 2)), 10.001))
    topics = [t for t, _, _ in out]
    assert topics == ["/ddhcd/SHAFT", "/ddhcd/POSITION", "/ddhcd/applied"]
    _, pos, ns = out[1]
    assert ns == 10_001_000_000
    assert pos["Position"] == pytest.approx(123.4, abs=0.01)  # mm, as the DBC has it
    assert "E2E_CRC" not in pos and "E2E_Counter" not in pos
    assert pos["AppliedSource_name"] == "planned" and pos["AppliedPiston_name"] == "motor"
    # what was applied at sample 299, reported with sample 300: modes as -1/0/+1
    assert out[2][1] == {"sample": 299, "mode_piston": -1, "mode_rod": 1,
                         "source": "planned", "age": 2}


def test_tracking_pairs_the_position_with_the_reference_it_was_held_against():
    c = P.Codec()
    dec, out = _decoder()
    dec.feed(c.shaft(300, 1.0, 157.0, 0))
    dec.feed(c.position(300, 0.1, 0, (IDLE, IDLE, "fresh", 0)))
    dec.feed(c.ctrl_log(301, 0.5, -0.2, 0.1005, 0.0))  # logged with the decision for 301
    track = [m for t, m, _ in out if t == "/ddhcd/tracking"]
    assert track == [pytest.approx({"sample": 300, "position_mm": 100.0,
                                    "reference_mm": 100.5, "error_mm": -0.5})]
    assert set(track[0]) == set(TRACKING_SCHEMA["properties"])


def test_a_bad_frame_is_counted_by_class_and_published():
    c = P.Codec()
    dec, out = _decoder()
    good = c.pressure(0, 47e5, 40e5, 0)
    dec.feed(can.Message(arbitration_id=P.PRESSURE, is_extended_id=False,
                         data=bytes([good.data[0] ^ 0xFF]) + bytes(good.data[1:])))
    dec.feed(can.Message(arbitration_id=0x333, is_extended_id=False, data=bytes(8)))
    assert dict(dec.rejected) == {"bad_crc": 1, "unknown_id": 1}
    assert out[-1] == ("/ddhcd/rejected", {"bad_crc": 1, "unknown_id": 1}, 0)


def test_every_frame_has_a_schema_with_every_signal_it_publishes():
    c = P.Codec()
    schemas = frame_schemas(c)
    assert set(schemas) == {m.name for m in c.db.messages}
    dec, out = _decoder()
    dec.feed(c.shaft(7, 1.0, 157.0, 0))
    dec.feed(c.encode(P.CTRL_STATUS, {"State": P.STATE["RUN"], "Reason": P.REASON["none"],
                                      "Rejected": 0, "DeadlineMisses": 3, "GainsId": 0}))
    assert out[-1][1]["State_name"] == "RUN" and out[-1][1]["DeadlineMisses"] == 3
    for topic, msg, _ in out:
        props = schemas[topic.removeprefix("/ddhcd/")]["properties"]
        assert set(msg) <= set(props), (topic, set(msg) - set(props))


def test_the_shipped_layout_is_the_generated_one_and_plots_only_served_fields():
    """deploy/foxglove-layout.json is what ``ddhcd live --write-layout`` writes, and every
    series it plots is a field of a topic the live view advertises."""
    import json
    from pathlib import Path

    from ddhcd_rt.ops.live import APPLIED_SCHEMA, CHAMBERS_SCHEMA, PLOTS, STATES, layout_json

    pytest.importorskip("foxglove")
    shipped = Path(__file__).resolve().parents[2] / "deploy" / "foxglove-layout.json"
    assert json.loads(shipped.read_text()) == json.loads(layout_json())
    schemas = {f"/ddhcd/{n}": s for n, s in frame_schemas(P.Codec()).items()}
    schemas |= {"/ddhcd/tracking": TRACKING_SCHEMA, "/ddhcd/applied": APPLIED_SCHEMA,
                "/ddhcd/chambers": CHAMBERS_SCHEMA}
    paths = [p for _, series in PLOTS for p, _ in series] + [p for p, _ in STATES]
    for path in paths:
        topic, field = path.rsplit(".", 1)
        assert field in schemas[topic]["properties"], path
    assert all(p in shipped.read_text() for p in paths)



def test_the_failed_chambers_are_published_by_name():
    """CTRL_INFO group 7 (the health monitor's bit masks) becomes /ddhcd/chambers: the
    failed chambers of each bank and a name for the state panel."""
    from ddhcd_rt.ops.live import CHAMBERS_SCHEMA

    c = P.Codec()
    dec, out = _decoder()
    dec.feed(c.encode(P.CTRL_INFO, {"Mux": 7, "FailedPiston": 0, "FailedRod": 0}))
    dec.feed(c.encode(P.CTRL_INFO, {"Mux": 7, "FailedPiston": (1 << 3) | (1 << 17),
                                    "FailedRod": 1 << 12}))
    got = [m for t, m, _ in out if t == "/ddhcd/chambers"]
    assert got[0] == {"failed": "none", "count": 0, "failed_piston": [], "failed_rod": []}
    assert got[1] == {"failed": "piston 3, piston 17, rod 12", "count": 3,
                      "failed_piston": [3, 17], "failed_rod": [12]}
    assert set(got[1]) == set(CHAMBERS_SCHEMA["properties"])
