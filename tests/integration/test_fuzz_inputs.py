"""Fuzzing what a user or the bus hands in besides frames: the gain
JSON loader, the reference CSV, the config TOML, the udp_multicast datagram unpacking,
and the live view's and ``ddhcd status``' decoders. Each input is refused with the
product's own error (GainError, ConfigError, MalformedFrame) or taken, never an
exception of another kind. Seeded in the host tier; ``DDHCD_FUZZ_EXAMPLES=N pytest -m
fuzz`` runs them longer and randomised."""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import socket

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ddhcd_rt.config.params import default_params, load_params
from ddhcd_rt.control.gains import decode_document, default_gains_path, validate
from ddhcd_rt.control.references import position_reference
from ddhcd_rt.core.errors import ConfigError, GainError
from ddhcd_rt.wire import protocol as P

pytestmark = [pytest.mark.fuzz, pytest.mark.offline]
RANDOM = os.environ.get("DDHCD_FUZZ_EXAMPLES") is not None
FUZZ = settings(max_examples=int(os.environ.get("DDHCD_FUZZ_EXAMPLES", "150")), deadline=None,
                derandomize=not RANDOM,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
PARAMS = default_params()
SHIPPED = json.loads(default_gains_path().read_text())

JSON_LEAF = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30),
                      st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
JSON = st.recursive(JSON_LEAF, lambda c: st.one_of(st.lists(c, max_size=4),
                                                   st.dictionaries(st.text(max_size=6), c,
                                                                   max_size=4)),
                    max_leaves=12)


def _mutate(doc, path, value):
    """``doc`` with the value at ``path`` (a list of keys/indices, cut where it ends)."""
    doc = json.loads(json.dumps(doc))
    node = doc
    for i, key in enumerate(path):
        if isinstance(node, dict) and node:
            k = sorted(node)[key % len(node)]
        elif isinstance(node, list) and node:
            k = key % len(node)
        else:
            break
        if i == len(path) - 1 or not isinstance(node[k], dict | list):
            node[k] = value
            break
        node = node[k]
    return doc


@FUZZ
@given(path=st.lists(st.integers(0, 50), min_size=1, max_size=4), value=JSON,
       raw=st.one_of(st.none(), st.binary(max_size=200)))
def test_the_gain_loader_refuses_or_takes_never_crashes(path, value, raw):
    """The shipped set with one value anywhere replaced by any JSON, or random bytes."""
    text = raw if raw is not None else json.dumps(_mutate(SHIPPED, path, value)).encode()
    with contextlib.suppress(GainError):
        validate(decode_document(text), PARAMS.fingerprint(), PARAMS.ddm.sample_period_s)


CELL = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                 st.integers(-10**6, 10**6).map(str), st.text(max_size=5))


@FUZZ
@given(rows=st.lists(st.tuples(CELL, CELL), max_size=12),
       times=st.lists(st.floats(-1e12, 1e12, allow_nan=False), min_size=0, max_size=10),
       header=st.sampled_from(["t_s,position_m", "position_m,t_s", "t,x", ""]))
def test_the_reference_csv_refuses_or_fits_never_crashes(tmp_path_factory, rows, times,
                                                         header):
    """Random cells, or increasing random times with positions in the stroke: refused in
    one line or fitted, and a fitted one has a finite jet everywhere it is asked."""
    d = tmp_path_factory.mktemp("csv")
    times = sorted(set(times))
    body = [f"{a},{b}" for a, b in rows] or [
        f"{t!r},{random.Random(i).uniform(0.02, 0.18)!r}" for i, t in enumerate(times)]
    p = d / "r.csv"
    p.write_text("\n".join([header, *body]) + "\n")
    try:
        ref = position_reference(PARAMS, str(p))
    except ConfigError:
        return
    for t in (ref.lo, 0.0, 1.0, 1e3):
        assert all(math.isfinite(v) for v in ref.jet(t))


TOML_VALUE = st.one_of(st.integers(-10**20, 10**20).map(str),
                       st.floats(allow_nan=True, allow_infinity=True).map(
                           lambda f: "nan" if math.isnan(f) else
                           ("inf" if f > 0 else "-inf") if math.isinf(f) else repr(f)),
                       st.booleans().map(lambda b: str(b).lower()),
                       st.text(max_size=6).map(json.dumps), st.just("[1, 2]"),
                       st.just("{a = 1}"), st.text(max_size=8))
SECTIONS = sorted(PARAMS.to_dict())


@FUZZ
@given(section=st.sampled_from([*SECTIONS, "nosuch"]), key_i=st.integers(0, 40),
       value=TOML_VALUE, junk=st.one_of(st.none(), st.text(max_size=40)))
def test_the_config_toml_refuses_or_loads_never_crashes(tmp_path_factory, section, key_i,
                                                        value, junk):
    keys = sorted(PARAMS.to_dict().get(section, {"x": 0})) + ["nosuch_key"]
    key = keys[key_i % len(keys)]
    p = tmp_path_factory.mktemp("toml") / "c.toml"
    p.write_text(junk if junk is not None else f"[{section}]\n{key} = {value}\n")
    with contextlib.suppress(ConfigError):
        load_params(p)


@pytest.fixture(scope="module")
def udp_pair():
    from ddhcd_rt.wire.bus import open_bus

    group = f"239.255.{random.randint(0, 255)}.{random.randint(1, 253)}"
    bus = open_bus(f"udp_multicast:{group}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    yield bus, tx, (group, bus._multicast.port)
    tx.close()
    bus.shutdown()


@FUZZ
@given(datagrams=st.lists(st.binary(max_size=300), min_size=1, max_size=10))
def test_a_udp_datagram_is_a_frame_or_malformed_never_a_bus_error(udp_pair, datagrams):
    """Whatever arrives on the group: a frame, or MalformedFrame (one rejected frame),
    never the CanOperationError a bus that is down raises, nor anything else. A marker
    frame sent after the datagrams says when they have all been read."""
    from ddhcd_rt.wire.bus import MalformedFrame

    bus, tx, addr = udp_pair
    for d in datagrams:
        tx.sendto(d, addr)
    marker = can.Message(arbitration_id=0x7EF, data=b"\xfe" * 8, is_extended_id=False)
    bus.send(marker)
    for _ in range(len(datagrams) + 50):
        try:
            m = bus.recv(timeout=5.0)
        except MalformedFrame:
            continue
        assert m is not None, "the marker never came back"
        if m.arbitration_id == 0x7EF and bytes(m.data) == b"\xfe" * 8:
            return
    raise AssertionError("the marker was not among the frames read")


FRAME = st.builds(lambda fid, data, ext: can.Message(arbitration_id=fid, data=data,
                                                     is_extended_id=ext, timestamp=1.0),
                  st.one_of(st.sampled_from(sorted(m.frame_id for m in P.Codec().db.messages)),
                            st.integers(0, 0x7FF)),
                  st.binary(max_size=8), st.booleans())


@FUZZ
@given(frames=st.lists(FRAME, min_size=1, max_size=40))
def test_the_live_and_status_decoders_take_any_frame(frames):
    from ddhcd_rt.ops.live import LiveDecoder
    from ddhcd_rt.ops.status import StatusListener

    got = []
    live = LiveDecoder(lambda topic, msg, t_ns: got.append(topic))
    status = StatusListener(bus=None)
    for m in frames:
        live.feed(m)
        status.feed(m)
    status.complete()
