"""Typed messages and the dataflow declaration: every message type round-trips for any sizes, every topic
a service publishes is declared, and the services, the ACL and the recorder read one declaration."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scc_net.emulator import dataflow, messages, security, wire
from scc_net.emulator.messages import Sizes
from scc_net.record.recording import SCHEMAS, schema_of, to_json


def _examples(sz: Sizes, slot: int = 7) -> list[messages.Message]:
    g = np.random.default_rng(sz.S)
    cw = wire.Codeword(slot, sz.S - 1, 11, bytes([0xAB, 0xE0]))
    return [
        messages.Truth(slot, g.normal(size=sz.n_x), g.normal(size=sz.n_x), g.normal(size=sz.n_u), 3.5, True),
        messages.Estimate(slot, g.normal(size=sz.n_x), g.normal(size=(sz.n_x, sz.n_x)), (g.random(sz.S) > 0.5) * 1.0),
        messages.Control(slot, g.normal(size=sz.n_u)),
        messages.Noise(slot, g.random(sz.S) > 0.5),
        messages.Grant(slot, g.integers(0, 7, sz.S)),
        messages.Queue(slot, -2.25),
        messages.Observation(slot, sz.S - 1, True, g.normal(size=3)),
        messages.Decoded(slot, sz.S - 1, True, g.normal(size=3)),
        messages.Sent(cw),
        messages.Rx(slot + 2, cw, wire.RxStatus.TRUNCATED),
        messages.Ack(slot, sz.S - 1, 4),
        messages.Downlink(slot, g.random(sz.S) > 0.5, g.integers(0, 7, sz.S), g.normal(size=sz.n_u),
                          [(wire.Codeword(slot, s, 8, bytes([s])), wire.RxStatus.ADMITTED) for s in range(sz.S)]),
        messages.Json(slot, {"grant": False}),
    ]


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("sizes", [Sizes(n_x=8, n_u=2, S=1), Sizes(n_x=8, n_u=2, S=4), Sizes(n_x=5, n_u=3, S=4)])
def test_every_message_type_round_trips(sizes):
    examples = _examples(sizes)
    assert {type(m) for m in examples} == set(messages.MESSAGES)
    for msg in examples:
        back = type(msg).decode(msg.encode(), sizes)
        for f in dataclasses.fields(msg):
            assert _same(getattr(back, f.name), getattr(msg, f.name)), (type(msg).__name__, f.name)
        assert back.slot == msg.slot


def test_a_message_of_other_sizes_is_refused():
    small, big = Sizes(8, 2, 1), Sizes(8, 2, 4)
    for msg in _examples(big):
        if isinstance(msg, (messages.Estimate, messages.Grant)):
            with pytest.raises(wire.WireError):
                type(msg).decode(msg.encode(), small)
    truth = _examples(big)[0]
    with pytest.raises(wire.WireError):
        messages.Truth.decode(truth.encode(), Sizes(6, 2, 4))


def test_the_bytes_are_the_wire_layout():
    """A typed message is a view over the wire format: the same bytes as the layout written out by hand."""
    x, x_des, u = np.arange(8.0), np.arange(8.0) + 10, np.array([1.5, -2.0])
    truth = messages.Truth(3, x, x_des, u, 4.0, False)
    assert truth.encode() == wire.header(wire.T.TRUTH, 3) + np.concatenate([x, x_des, u, [4.0, 0.0]]).astype(">f8").tobytes()
    est = messages.Estimate(3, x, np.eye(8), np.array([1.0, 0.0]))
    assert est.encode() == wire.encode_floats(wire.T.ESTIMATE, 3, x, np.eye(8).ravel(), np.array([1.0, 0.0]))


def test_every_service_topic_is_declared_and_under_its_own_tree():
    for tp in dataflow.TOPICS:
        assert schema_of(tp.key.format(s=0, service="plant")) in SCHEMAS
        if tp.publisher not in ("*", dataflow.LAUNCHER):
            svc = dataflow.service(tp.publisher)
            assert tp.key.startswith(svc.prefix.split("/")[0] + "/"), tp.key
    assert dataflow.topic("sensor/3/tx").message is messages.Sent
    assert dataflow.topic("link/rx/12").message is messages.Rx
    assert dataflow.topic("sensor/3/health").message is messages.Json
    assert dataflow.topic("nobody/declared/this") is None


def test_the_acl_and_the_launcher_read_the_declaration():
    names = dataflow.node_names(3, record=True)
    assert names == ["plant", "sensor-0", "sensor-1", "sensor-2", "link", "fusion", "controller", "rate_agent",
                     "recorder"]
    assert security.topics("sensor-2") == ["sensor/2/**"] and security.topics("rate_agent") == ["rate/**"]
    assert security.topics(dataflow.LAUNCHER) == ["ctl"]
    for name in names:
        assert dataflow.node_of(dataflow.own_tree(name)) == name


def test_the_recorder_body_of_each_type_has_its_fields():
    sz = Sizes(8, 2, 4)
    for msg in _examples(sz):
        key = next(tp.key for tp in dataflow.TOPICS if tp.message is type(msg)).format(s=3, service="link")
        body = to_json(key, msg.encode(), sz)
        assert "malformed" not in body or body["malformed"] is False, (key, body)
        assert body["slot"] == msg.slot
