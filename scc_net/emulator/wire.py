"""The emulator's binary wire format (version 1).

Every message starts with a 6-byte header, big-endian:

    version u8 | type u8 | slot u32

then a type-specific body. A codeword adds `sensor u16 | bits u16` (header
total 10 bytes, accounted separately from payload bits) and then the packed
payload, exactly ceil(bits / 8) bytes with zero padding. Numeric bodies are
float64 big-endian arrays. `decode_*` raise `WireError` on anything that does
not parse, so a malformed message is counted and dropped, never crashes a service.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

VERSION = 1
_HDR = struct.Struct(">BBI")
_CW = struct.Struct(">HH")
HEADER_BYTES = _HDR.size  # 6
CODEWORD_HEADER_BYTES = _HDR.size + _CW.size  # 10


class WireError(ValueError):
    pass


class T(IntEnum):
    CODEWORD = 1  # sensor -> link: as sent
    RX = 2  # link -> fusion: admitted codeword, or a notice that nothing arrives for this slot
    GRANT = 3  # rate agent -> sensors, link, fusion: r per sensor
    OBS = 4  # plant -> sensor: raw observation y and noise state
    NOISE = 5  # plant -> fusion, rate agent: noise state of every sensor
    ESTIMATE = 6  # fusion -> controller, rate agent: x̂_t, Σ_t|t, which sensors counted
    DECODED = 10  # fusion -> launcher/recorder: ŷ of one sensor's codeword (slot = its origin slot)
    QUEUE = 11  # rate agent -> recorder: virtual queue V_t before slot t's grant
    CONTROL = 7  # controller -> plant, fusion: u_ctl,t
    TRUTH = 8  # plant -> launcher/recorder only: x_t, x_des,t, J_t
    JSON = 9  # control plane and counters
    ACK = 12  # link -> sensor: the rate its decoder runs at for that slot's codeword (0: nothing usable)
    DOWNLINK = 13  # fusion -> sensors (scenario downlink): what the fusion used in a slot, to replicate it


class RxStatus(IntEnum):
    ADMITTED = 0
    EMPTY = 1  # the sensor sent nothing (0 bits)
    OVER_BUDGET = 2
    MALFORMED = 3
    DEADLINE = 4  # missed the slot's deadline (realtime)
    LOST = 5  # link impairment
    TRUNCATED = 6  # over budget, cut to the grant (prefix-decodable codecs only)
    IN_FLIGHT = 7  # admitted, but its delay ends after the run (reported once the run is over)


def header(kind: T, slot: int) -> bytes:
    return _HDR.pack(VERSION, int(kind), slot)


def parse_header(data: bytes) -> tuple[T, int, memoryview]:
    if len(data) < HEADER_BYTES:
        raise WireError(f"message of {len(data)} bytes is shorter than the {HEADER_BYTES}-byte header")
    version, kind, slot = _HDR.unpack_from(data)
    if version != VERSION:
        raise WireError(f"wire version {version}, expected {VERSION}")
    try:
        kind = T(kind)
    except ValueError:
        raise WireError(f"unknown message type {kind}") from None
    return kind, slot, memoryview(data)[HEADER_BYTES:]


def _expect(data: bytes, kind: T) -> tuple[int, memoryview]:
    k, slot, body = parse_header(data)
    if k != kind:
        raise WireError(f"message type {k.name}, expected {kind.name}")
    return slot, body


def floats(body: memoryview | bytes, n: int | None = None) -> np.ndarray:
    if len(body) % 8 or (n is not None and len(body) != 8 * n):
        raise WireError(f"float64 body of {len(body)} bytes, expected {8 * n if n is not None else 'a multiple of 8'}")
    return np.frombuffer(body, dtype=">f8").astype(np.float64)


def f8(*arrays: np.ndarray) -> bytes:
    return b"".join(np.asarray(a, dtype=">f8").tobytes() for a in arrays)


# ---------------------------------------------------------------- codewords


@dataclass(frozen=True)
class Codeword:
    slot: int
    sensor: int
    bits: int
    payload: bytes


def encode_codeword(cw: Codeword) -> bytes:
    return header(T.CODEWORD, cw.slot) + _CW.pack(cw.sensor, cw.bits) + cw.payload


def decode_codeword(data: bytes) -> Codeword:
    """Parse a codeword; checks length against bits and zero padding."""
    slot, body = _expect(data, T.CODEWORD)
    if len(body) < _CW.size:
        raise WireError("codeword header truncated")
    sensor, bits = _CW.unpack_from(body)
    payload = bytes(body[_CW.size:])
    if len(payload) != (bits + 7) // 8:
        raise WireError(f"payload of {len(payload)} bytes for {bits} declared bits, expected {(bits + 7) // 8}")
    if bits % 8 and payload[-1] & ((1 << (8 - bits % 8)) - 1):
        raise WireError("non-zero padding bits")
    return Codeword(slot, sensor, bits, payload)


NO_SLOT = 0xFFFFFFFF  # an RX that delivers nothing (a delayed link's first slots)
_RX = struct.Struct(">HIHB")  # sensor, origin slot, bits, status


def encode_rx(cw: Codeword, status: RxStatus, delivered: int) -> bytes:
    """What the link hands fusion in slot `delivered`: the codeword of slot cw.slot (earlier if delayed)."""
    return header(T.RX, delivered) + _RX.pack(cw.sensor, cw.slot, cw.bits, int(status)) + cw.payload


def decode_rx(data: bytes) -> tuple[Codeword, RxStatus, int]:
    delivered, body = _expect(data, T.RX)
    if len(body) < _RX.size:
        raise WireError(f"rx body of {len(body)} bytes is shorter than its {_RX.size}-byte header")
    sensor, origin, bits, status = _RX.unpack_from(body)
    try:
        status = RxStatus(status)
    except ValueError:
        raise WireError(f"unknown rx status {status}") from None
    return Codeword(origin, sensor, bits, bytes(body[_RX.size:])), status, delivered


_ACK = struct.Struct(">HB")  # sensor, rate
ACK_BYTES = HEADER_BYTES + _ACK.size  # 9, counted with the shim's header bytes


def encode_ack(slot: int, sensor: int, rate: int) -> bytes:
    """The link-layer acknowledgement of sensor s's slot-t codeword: what its decoder will decode it at."""
    return header(T.ACK, slot) + _ACK.pack(sensor, rate)


def decode_ack(data: bytes) -> tuple[int, int, int]:
    slot, body = _expect(data, T.ACK)
    if len(body) != _ACK.size:
        raise WireError(f"ack body of {len(body)} bytes, expected {_ACK.size}")
    sensor, rate = _ACK.unpack_from(body)
    return slot, sensor, rate


_DL = struct.Struct(">HIHBH")  # per sensor: sensor, origin slot, bits, status, payload bytes


def encode_downlink(slot: int, bad: np.ndarray, r: np.ndarray, u: np.ndarray,
                    rx: list[tuple[Codeword, RxStatus]]) -> bytes:
    """Everything the fusion took in slot t (noise states, grant, control, each sensor's link message), so that
    a sensor's replica of it reaches the same prior bit for bit."""
    body = [bytes(np.asarray(bad, dtype=np.uint8)), bytes(np.asarray(r, dtype=np.uint8)), f8(u)]
    body += [_DL.pack(cw.sensor, cw.slot, cw.bits, int(st), len(cw.payload)) + cw.payload for cw, st in rx]
    return header(T.DOWNLINK, slot) + b"".join(body)


def decode_downlink(data: bytes, n_sensors: int, n_u: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray,
                                                                     list[tuple[Codeword, RxStatus]]]:
    """The fusion's slot for S = n_sensors and a control of n_u float64s (the scene's)."""
    slot, body = _expect(data, T.DOWNLINK)
    head = 2 * n_sensors + 8 * n_u
    if len(body) < head:
        raise WireError(f"downlink body of {len(body)} bytes is shorter than its {head}-byte head")
    bad = np.frombuffer(body[:n_sensors], dtype=np.uint8).astype(bool)
    r = np.frombuffer(body[n_sensors:2 * n_sensors], dtype=np.uint8).astype(np.int64)
    u, at, rx = floats(body[2 * n_sensors:head], n_u), head, []
    for _ in range(n_sensors):
        if len(body) < at + _DL.size:
            raise WireError("downlink truncated in its link messages")
        sensor, origin, bits, status, n = _DL.unpack_from(body, at)
        at += _DL.size
        if len(body) < at + n:
            raise WireError("downlink truncated in a payload")
        try:
            status = RxStatus(status)
        except ValueError:
            raise WireError(f"unknown rx status {status}") from None
        rx.append((Codeword(origin, sensor, bits, bytes(body[at:at + n])), status))
        at += n
    if at != len(body):
        raise WireError(f"downlink of {len(body)} bytes has {len(body) - at} bytes after its last link message")
    return slot, bad, r, u, rx


# ---------------------------------------------------------------- numeric messages


def encode_grant(slot: int, r: np.ndarray) -> bytes:
    return header(T.GRANT, slot) + bytes(np.asarray(r, dtype=np.uint8))


def decode_grant(data: bytes, n_sensors: int) -> tuple[int, np.ndarray]:
    slot, body = _expect(data, T.GRANT)
    if len(body) != n_sensors:
        raise WireError(f"grant for {len(body)} sensors, expected {n_sensors}")
    return slot, np.frombuffer(body, dtype=np.uint8).astype(np.int64)


_OBS = struct.Struct(">HB")  # sensor, bad


def encode_obs(slot: int, sensor: int, bad: bool, y: np.ndarray) -> bytes:
    return header(T.OBS, slot) + _OBS.pack(sensor, int(bad)) + f8(y)


def decode_obs(data: bytes) -> tuple[int, int, bool, np.ndarray]:
    slot, body = _expect(data, T.OBS)
    if len(body) < _OBS.size:
        raise WireError(f"observation body of {len(body)} bytes is shorter than its {_OBS.size}-byte header")
    sensor, bad = _OBS.unpack_from(body)
    return slot, sensor, bool(bad), floats(body[_OBS.size:])


def encode_flags(kind: T, slot: int, flags: np.ndarray) -> bytes:
    return header(kind, slot) + bytes(np.asarray(flags, dtype=np.uint8))


def decode_flags(data: bytes, kind: T) -> tuple[int, np.ndarray]:
    slot, body = _expect(data, kind)
    return slot, np.frombuffer(body, dtype=np.uint8).astype(bool)


def encode_floats(kind: T, slot: int, *arrays: np.ndarray) -> bytes:
    return header(kind, slot) + f8(*arrays)


def decode_floats(data: bytes, kind: T, n: int | None = None) -> tuple[int, np.ndarray]:
    slot, body = _expect(data, kind)
    return slot, floats(body, n)


def encode_json(slot: int, obj: dict) -> bytes:
    return header(T.JSON, slot) + json.dumps(obj, separators=(",", ":")).encode()


def decode_json(data: bytes) -> tuple[int, dict]:
    slot, body = _expect(data, T.JSON)
    try:
        obj = json.loads(bytes(body))
    except (ValueError, RecursionError) as e:  # bad JSON, bad UTF-8, or nesting deep enough to blow the stack
        raise WireError(f"bad JSON body: {e}") from None
    if not isinstance(obj, dict):
        raise WireError(f"JSON body is a {type(obj).__name__}, expected an object")
    return slot, obj
