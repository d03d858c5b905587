"""Hostile bytes: every decoder raises WireError and nothing else; the shim, recorder and launcher never crash.

Also the lockstep inbox: a message whose header names a slot outside the run is the current slot's
(malformed), never a future message the service would wait for.
"""
from __future__ import annotations

import asyncio

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from scc_net.emulator import wire
from scc_net.emulator.launcher import _ingest, collector
from scc_net.core.scenario import load
from scc_net.record.recording import SCHEMAS, schema_of, to_json
from scc_net.emulator.messages import Sizes
from scc_net.emulator.service import Inbox
from scc_net.emulator.shim import admit

from .conftest import FakeNode

MULTI = load("paper-multi")
S = MULTI.S
TOPICS = ["plant/truth", "plant/noise", "plant/obs/1", "rate/grant", "rate/queue", "sensor/2/tx", "link/rx/2",
          "link/ack/2", "fusion/downlink",
          "fusion/estimate", "fusion/decoded", "controller/u", "link/stats", "ctl"]

# Random bytes rarely pass the version check, so most inputs carry a valid header of any type, then
# random bytes or float64s that may be NaN or infinite.
_header = st.builds(lambda k, slot: wire.header(wire.T(k), slot), st.sampled_from([int(k) for k in wire.T]),
                    st.integers(0, 2**32 - 1))
_floats = st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=90).map(wire.f8)
hostile = st.one_of(st.binary(max_size=64), st.builds(bytes.__add__, _header, st.binary(max_size=200)),
                    st.builds(bytes.__add__, _header, _floats))

DECODERS = [
    wire.parse_header, wire.decode_codeword, wire.decode_rx, wire.decode_obs, wire.decode_json, wire.decode_ack,
    lambda d: wire.decode_downlink(d, S, 2),
    lambda d: wire.decode_grant(d, S),
    lambda d: wire.decode_flags(d, wire.T.NOISE),
    lambda d: wire.decode_floats(d, wire.T.TRUTH),
    lambda d: wire.decode_floats(d, wire.T.CONTROL, 2),
]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=hostile)
def test_every_decoder_raises_only_wire_error(data):
    for decode in DECODERS:
        try:
            decode(data)
        except wire.WireError:
            pass


@settings(max_examples=300, deadline=None)
@given(data=hostile, t=st.integers(0, 300), granted=st.integers(0, 64), truncate=st.booleans())
def test_shim_counts_anything_and_never_raises(data, t, granted, truncate):
    cw, status, offered = admit(data, 2, t, granted, truncate)
    assert isinstance(status, wire.RxStatus) and offered >= 0
    if status in (wire.RxStatus.ADMITTED, wire.RxStatus.TRUNCATED):
        assert cw.slot == t and cw.sensor == 2 and cw.bits <= granted


@settings(max_examples=200, deadline=None)
@given(data=hostile, topic=st.sampled_from(TOPICS))
@example(data=wire.encode_floats(wire.T.DECODED, 0, [float("inf"), 1.0]), topic="fusion/decoded").via("by hand")
@example(data=wire.encode_floats(wire.T.TRUTH, 0, [1.0]), topic="plant/truth").via("by hand")
def test_recorder_and_launcher_take_anything(data, topic):
    body = to_json(topic, data, Sizes.of(MULTI))  # the recorder's conversion
    assert schema_of(topic) in SCHEMAS and isinstance(body["slot"], int) and "wire" in body
    _ingest(collector(MULTI, 10), f"scc/run/{topic}", data)  # the launcher's


def test_short_rx_and_obs_are_wire_errors():
    with pytest.raises(wire.WireError):
        wire.decode_rx(wire.header(wire.T.RX, 2) + b"\x00\x01\x02")  # nine bytes on link/rx/2, the case
    with pytest.raises(wire.WireError):
        wire.decode_obs(wire.header(wire.T.OBS, 2) + b"\x00\x01")


def test_out_of_window_slot_is_the_current_slots_message():
    """Garbage whose header says slot 3853596089 (--fault 1=garbage --seed 9) must not be held as early."""

    async def go() -> list[bytes]:
        node = FakeNode()
        inbox = Inbox(node, "sensor/1/tx", slots=300)
        early = wire.header(wire.T.CODEWORD, 300)  # the end-of-run slot is inside the window
        junk = wire.header(wire.T.CODEWORD, 3853596089) + b"\x00\x01"
        for data in (early, junk, wire.header(wire.T.CODEWORD, 1)):
            node.queues["sensor/1/tx"].put_nowait(("k", data, 0.0, 0.0))
        got = [(await asyncio.wait_for(inbox.get(t), 2))[0] for t in (0, 1)]
        assert inbox.early == {300: [(early, 0.0)]}
        return got

    got = asyncio.run(go())
    assert got[0].startswith(wire.header(wire.T.CODEWORD, 3853596089))
    assert admit(got[0], 1, 0, 8, False)[1] == wire.RxStatus.MALFORMED
