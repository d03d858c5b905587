"""Typed messages: one dataclass per message type, over the byte layouts of `wire` (version 1).

Each has `encode() -> bytes` and `decode(data, sizes) -> message` (raising `wire.WireError` on anything
that does not parse), and `to_json()`, the body the recorder writes. The sizes come from the scenario
(`Sizes.of`): no reader slices a vector by position.
"""
from __future__ import annotations

import base64
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from scc_net.emulator import wire
from scc_net.emulator.wire import Codeword, RxStatus


@dataclass(frozen=True)
class Sizes:
    """The sizes a message layout depends on: state n_x, control n_u, sensors S."""

    n_x: int
    n_u: int
    S: int

    @classmethod
    def of(cls, scn) -> "Sizes":
        plant = scn.plant()
        return cls(n_x=plant.F.shape[0], n_u=plant.G.shape[1], S=scn.S)


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


class Message:
    """Base of the typed messages: `slot` is the slot the header carries."""

    schema: ClassVar[str]  # the MCAP schema name of its JSON body
    slot: int

    def encode(self) -> bytes:
        raise NotImplementedError

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Message":
        raise NotImplementedError

    def to_json(self) -> dict[str, Any]:
        raise NotImplementedError


@dataclass(frozen=True)
class Truth(Message):
    """plant -> launcher, recorder: the true state, its reference, the control applied, the stage cost."""

    schema: ClassVar[str] = "scc.Truth"
    slot: int
    x: np.ndarray
    x_des: np.ndarray
    u: np.ndarray
    cost: float
    control_missed: bool  # no control came in time: the vehicle coasted (u = 0)

    def encode(self) -> bytes:
        return wire.encode_floats(wire.T.TRUTH, self.slot, self.x, self.x_des, self.u,
                                  np.array([self.cost, float(self.control_missed)]))

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Truth":
        n_x, n_u = sizes.n_x, sizes.n_u
        slot, v = wire.decode_floats(data, wire.T.TRUTH, 2 * n_x + n_u + 2)
        return cls(slot, v[:n_x], v[n_x:2 * n_x], v[2 * n_x:2 * n_x + n_u], float(v[-2]), bool(v[-1] > 0))

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "x": self.x.tolist(), "x_des": self.x_des.tolist(), "u": self.u.tolist(),
                "cost": self.cost, "control_missed": self.control_missed}


@dataclass(frozen=True)
class Estimate(Message):
    """fusion -> controller, rate agent: x̂_t|t, Σ_t|t and which sensors' codewords counted."""

    schema: ClassVar[str] = "scc.Estimate"
    slot: int
    x_hat: np.ndarray  # (n_x,)
    Sigma: np.ndarray  # (n_x, n_x)
    counted: np.ndarray  # (S,) > 0 where a sensor's codeword counted

    def encode(self) -> bytes:
        return wire.encode_floats(wire.T.ESTIMATE, self.slot, self.x_hat, np.asarray(self.Sigma).ravel(), self.counted)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Estimate":
        n = sizes.n_x
        slot, v = wire.decode_floats(data, wire.T.ESTIMATE, n + n * n + sizes.S)
        return cls(slot, v[:n], v[n:n + n * n].reshape(n, n), v[n + n * n:])

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "x_hat": self.x_hat.tolist(), "Sigma": self.Sigma.tolist(),
                "sent": (self.counted > 0).tolist()}


@dataclass(frozen=True)
class Control(Message):
    """controller -> plant (`controller/u`), plant -> fusion (`plant/applied`): u_ctl,t."""

    schema: ClassVar[str] = "scc.Control"
    slot: int
    u: np.ndarray  # (n_u,)

    def encode(self) -> bytes:
        return wire.encode_floats(wire.T.CONTROL, self.slot, self.u)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Control":
        slot, u = wire.decode_floats(data, wire.T.CONTROL, sizes.n_u)
        return cls(slot, u)

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "u": self.u.tolist()}


@dataclass(frozen=True)
class Noise(Message):
    """plant -> fusion, rate agent: every sensor's noise state W_t (True: bad)."""

    schema: ClassVar[str] = "scc.Noise"
    slot: int
    bad: np.ndarray  # (S,) bool

    def encode(self) -> bytes:
        return wire.encode_flags(wire.T.NOISE, self.slot, self.bad)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Noise":
        slot, bad = wire.decode_flags(data, wire.T.NOISE)
        return cls(slot, bad)

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "bad": self.bad.tolist()}


@dataclass(frozen=True)
class Grant(Message):
    """rate agent -> sensors, link, fusion: bits per latent element r_t^s."""

    schema: ClassVar[str] = "scc.Grant"
    slot: int
    r: np.ndarray  # (S,) int64

    def encode(self) -> bytes:
        return wire.encode_grant(self.slot, self.r)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Grant":
        slot, r = wire.decode_grant(data, sizes.S)
        return cls(slot, r)

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "r": self.r.tolist()}


@dataclass(frozen=True)
class Queue(Message):
    """rate agent -> recorder: the virtual queue V_t before slot t's grant."""

    schema: ClassVar[str] = "scc.Queue"
    slot: int
    V: float

    def encode(self) -> bytes:
        return wire.encode_floats(wire.T.QUEUE, self.slot, np.array([self.V]))

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Queue":
        slot, v = wire.decode_floats(data, wire.T.QUEUE, 1)
        return cls(slot, float(v[0]))

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "V": self.V}


@dataclass(frozen=True)
class Observation(Message):
    """plant -> sensor s: its raw observation y_t^s and noise state."""

    schema: ClassVar[str] = "scc.Observation"
    slot: int
    sensor: int
    bad: bool
    y: np.ndarray

    def encode(self) -> bytes:
        return wire.encode_obs(self.slot, self.sensor, self.bad, self.y)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Observation":
        return cls(*wire.decode_obs(data))

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "sensor": self.sensor, "bad": self.bad, "y": self.y.tolist()}


@dataclass(frozen=True)
class Decoded(Message):
    """fusion -> launcher, recorder: ŷ of one sensor's codeword; `slot` is the codeword's origin slot."""

    schema: ClassVar[str] = "scc.Decoded"
    slot: int
    sensor: int
    sent: bool  # whether anything was decoded (False: ŷ is the decoder's output on silence)
    y_hat: np.ndarray

    def encode(self) -> bytes:
        return wire.encode_floats(wire.T.DECODED, self.slot, np.array([self.sensor, float(self.sent)]), self.y_hat)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Decoded":
        slot, v = wire.decode_floats(data, wire.T.DECODED)
        if len(v) < 2 or not (0 <= v[0] < sizes.S and v[0] == int(v[0])):
            raise wire.WireError(f"decoded message names no sensor of {sizes.S}")
        return cls(slot, int(v[0]), bool(v[1]), v[2:])

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "sensor": self.sensor, "sent": self.sent, "y_hat": self.y_hat.tolist()}


@dataclass(frozen=True)
class Sent(Message):
    """sensor s -> link: its codeword as sent (`wire.Codeword`)."""

    schema: ClassVar[str] = "scc.Codeword"
    codeword: Codeword

    @property
    def slot(self) -> int:  # type: ignore[override]
        return self.codeword.slot

    def encode(self) -> bytes:
        return wire.encode_codeword(self.codeword)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Sent":
        return cls(wire.decode_codeword(data))

    def to_json(self) -> dict[str, Any]:
        cw = self.codeword
        return {"slot": cw.slot, "bits": cw.bits, "payload": _b64(cw.payload), "malformed": False}


@dataclass(frozen=True)
class Rx(Message):
    """link -> fusion: what it delivers in slot `slot` (the codeword of an earlier slot on a delayed link)."""

    schema: ClassVar[str] = "scc.Rx"
    slot: int  # the slot it is delivered in
    codeword: Codeword  # its `slot` is the origin slot (wire.NO_SLOT: nothing yet on a delayed link)
    status: RxStatus

    def encode(self) -> bytes:
        return wire.encode_rx(self.codeword, self.status, self.slot)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Rx":
        cw, status, delivered = wire.decode_rx(data)
        return cls(delivered, cw, status)

    def to_json(self) -> dict[str, Any]:
        cw = self.codeword
        return {"slot": self.slot, "sensor": cw.sensor, "origin_slot": -1 if cw.slot == wire.NO_SLOT else cw.slot,
                "bits": cw.bits, "status": self.status.name, "payload": _b64(cw.payload)}


@dataclass(frozen=True)
class Ack(Message):
    """link -> sensor s: the rate its decoder decodes slot `slot`'s codeword at (0: nothing usable)."""

    schema: ClassVar[str] = "scc.Ack"
    slot: int
    sensor: int
    rate: int

    def encode(self) -> bytes:
        return wire.encode_ack(self.slot, self.sensor, self.rate)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Ack":
        return cls(*wire.decode_ack(data))

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "sensor": self.sensor, "rate": self.rate}


@dataclass(frozen=True)
class Downlink(Message):
    """fusion -> sensors (scenario downlink): everything the fusion took in a slot, to replicate it."""

    schema: ClassVar[str] = "scc.Downlink"
    slot: int
    bad: np.ndarray
    r: np.ndarray
    u: np.ndarray
    rx: list[tuple[Codeword, RxStatus]]

    def encode(self) -> bytes:
        return wire.encode_downlink(self.slot, self.bad, self.r, self.u, self.rx)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Downlink":
        return cls(*wire.decode_downlink(data, sizes.S, sizes.n_u))

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "bad": self.bad.tolist(), "r": self.r.tolist(), "u": self.u.tolist(),
                "status": [st.name for _, st in self.rx]}


@dataclass(frozen=True)
class Json(Message):
    """Control plane, counters and notes (`ctl`, `*/stats`, `*/health`, `*/inputs`, `*/resend`)."""

    schema: ClassVar[str] = "scc.Json"
    slot: int
    body: dict

    def encode(self) -> bytes:
        return wire.encode_json(self.slot, self.body)

    @classmethod
    def decode(cls, data: bytes, sizes: Sizes) -> "Json":
        return cls(*wire.decode_json(data))

    def to_json(self) -> dict[str, Any]:
        return {"slot": self.slot, "body": self.body}


MESSAGES: tuple[type[Message], ...] = (Truth, Estimate, Control, Noise, Grant, Queue, Observation, Decoded, Sent,
                                       Rx, Ack, Downlink, Json)
