"""MCAP recordings of emulator runs: one channel per Zenoh topic, JSON with JSON Schema.

Every message is stored as JSON that Foxglove-compatible tools decode (fields
named as in the paper: x, x_des, x_hat, Sigma, u, y, y_hat, r, V, ...), plus
`wire`: the exact bytes that crossed Zenoh, base64, so codeword payloads stay
bit-exact and `scc-net replay` can republish them. Every message has `slot`.
log_time is the recorder's receive clock, publish_time the publisher's (Zenoh HLC).
The run spec, scenario TOML and versions go in MCAP metadata.

The recorder flushes a chunk at the end of every slot, so a killed run's file
is readable up to the last completed slot (`read` says where it stopped).
"""
from __future__ import annotations

import base64
import json
import os
import platform
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC as MAGIC
from mcap.writer import CompressionType, Writer

from scc_net import __version__
from scc_net.core.scenario import parse
from scc_net.emulator import dataflow, wire
from scc_net.emulator.messages import Sent, Sizes
from scc_net.core.provenance import machine

PROFILE = "scc-net"
# 2: the plant says what it applied (`plant/applied`) and the fusion predicts with that; a slot the control
# missed is complete without one.
FORMAT = 2
SAMPLES = Path(__file__).resolve().parents[1] / "samples"  # shipped recordings, package data


def output_dir(recording: Path | str) -> Path:
    """Where files derived from a recording (its .rrd, its plots) go by default: next to a user's run;
    for a shipped sample, $XDG_CACHE_HOME/scc-net/samples/<name>/, so the checkout gets no stray file."""
    path = Path(recording).resolve()
    if not path.is_relative_to(SAMPLES):
        return path.parent
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "scc-net" / "samples" / path.stem
_B64 = {"type": "string", "contentEncoding": "base64"}
_VEC = {"type": "array", "items": {"type": "number"}}


def _schema(title: str, props: dict[str, Any]) -> dict:
    return {"title": title, "type": "object",
            "properties": {"slot": {"type": "integer"}, "wire": _B64, **props}, "required": ["slot", "wire"]}


SCHEMAS: dict[str, dict] = {
    "scc.Truth": _schema("scc.Truth", {"x": _VEC, "x_des": _VEC, "u": _VEC, "cost": {"type": "number"},
                                       "control_missed": {"type": "boolean"}}),
    "scc.Noise": _schema("scc.Noise", {"bad": {"type": "array", "items": {"type": "boolean"}}}),
    "scc.Observation": _schema("scc.Observation", {"sensor": {"type": "integer"}, "bad": {"type": "boolean"},
                                                   "y": _VEC}),
    "scc.Grant": _schema("scc.Grant", {"r": {"type": "array", "items": {"type": "integer"}}}),
    "scc.Queue": _schema("scc.Queue", {"V": {"type": "number"}}),
    "scc.Codeword": _schema("scc.Codeword", {"sensor": {"type": "integer"}, "bits": {"type": "integer"},
                                             "payload": _B64, "malformed": {"type": "boolean"}}),
    "scc.Rx": _schema("scc.Rx", {"sensor": {"type": "integer"}, "origin_slot": {"type": "integer"},
                                 "bits": {"type": "integer"}, "status": {"type": "string"}, "payload": _B64}),
    "scc.Estimate": _schema("scc.Estimate", {"x_hat": _VEC, "Sigma": {"type": "array", "items": _VEC},
                                             "sent": {"type": "array", "items": {"type": "boolean"}}}),
    "scc.Decoded": _schema("scc.Decoded", {"sensor": {"type": "integer"}, "sent": {"type": "boolean"},
                                           "y_hat": _VEC}),
    "scc.Control": _schema("scc.Control", {"u": _VEC}),
    "scc.Ack": _schema("scc.Ack", {"sensor": {"type": "integer"}, "rate": {"type": "integer"}}),
    "scc.Downlink": _schema("scc.Downlink", {"bad": {"type": "array", "items": {"type": "boolean"}},
                                             "r": {"type": "array", "items": {"type": "integer"}}, "u": _VEC,
                                             "status": {"type": "array", "items": {"type": "string"}}}),
    "scc.Json": _schema("scc.Json", {"body": {"type": "object"}}),
}


def schema_of(topic: str) -> str:
    """The schema name of a topic (relative to scc/<run-id>/): its message type's (`dataflow`)."""
    return dataflow.message_type(topic).schema


def to_json(topic: str, data: bytes, sizes: Sizes) -> dict:
    """The JSON body of one message; a message that does not parse keeps its bytes and says so."""
    kind = dataflow.message_type(topic)
    out: dict[str, Any] = {"wire": base64.b64encode(data).decode()}
    if kind is Sent:
        out["sensor"] = dataflow.sensor_of(topic)
    try:
        out.update(kind.decode(data, sizes).to_json())
    except (wire.WireError, ValueError, IndexError, OverflowError):  # OverflowError: int(inf)
        if kind is Sent:  # a sensor's garbage: no slot, no bits
            out.update(slot=-1, bits=0, payload="", malformed=True)
        else:
            out.setdefault("slot", -1)
            out["malformed"] = True
    return out


class Recorder:
    """Writes one run's messages to MCAP; `end_slot` closes a chunk so a crash loses at most one slot."""

    def __init__(self, path: Path, spec: dict, scenario_toml: str):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(path, "wb")  # Writer.flush() at every slot end pushes the chunk to the OS
        self.w = Writer(self.f, compression=CompressionType.ZSTD)
        self.w.start(profile=PROFILE, library=f"scc-net {__version__}")
        self.sizes = Sizes.of(parse(spec["scenario"]))
        self.schemas = {name: self.w.register_schema(name, "jsonschema", json.dumps(s).encode())
                        for name, s in SCHEMAS.items()}
        self.channels: dict[str, int] = {}
        self.w.add_metadata("run", {"spec": json.dumps(spec), "run_id": spec["run_id"], "format": str(FORMAT)})
        self.w.add_metadata("scenario", {"toml": scenario_toml})
        from importlib.metadata import version
        self.w.add_metadata("versions", {"scc-net": __version__, "python": platform.python_version(),
                                         **{p: version(p) for p in ("torch", "numpy", "scipy", "eclipse-zenoh",
                                                                     "mcap", "control")},
                                         "wire": str(wire.VERSION)})
        self.w.add_metadata("machine", machine())  # what decides the floats' last bits (`replay --verify`)
        self.w.flush()
        self.count = 0

    def write(self, topic: str, data: bytes, log_time: float, publish_time: float) -> dict:
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = self.w.register_channel(
                topic=topic, message_encoding="json", schema_id=self.schemas[schema_of(topic)])
        body = to_json(topic, data, self.sizes)
        self.w.add_message(ch, log_time=int(log_time * 1e9), data=json.dumps(body).encode(),
                           publish_time=int(publish_time * 1e9), sequence=self.count)
        self.count += 1
        return body

    def end_slot(self) -> None:
        self.w.flush()

    def close(self) -> None:
        self.w.finish()
        self.f.close()


# ---------------------------------------------------------------- reading


@dataclass
class Record:
    topic: str
    log_time: int
    publish_time: int
    body: dict

    @property
    def raw(self) -> bytes:
        return base64.b64decode(self.body["wire"])


@dataclass
class Recording:
    """A run as read back whole: its spec, metadata and messages, and where reading stopped if it had to."""

    path: Path
    spec: dict
    metadata: dict[str, dict[str, str]]
    records: list[Record]
    truncated: str | None = None  # None for a complete file, else what went wrong and where
    complete_slots: int = 0  # slots whose truth, estimate and control (or the plant's coasting) are all in
    damaged: bool = False  # the problem is damage before the end, not a clean cut of the tail

    def __iter__(self) -> Iterator[Record]:
        return iter(self.records)

    def topic(self, prefix: str) -> Iterator[Record]:
        return (r for r in self.records if r.topic.startswith(prefix))

    @property
    def n_sensors(self) -> int:
        return len(self.spec["scenario"]["sensors"])

    @cached_property
    def sizes(self) -> Sizes:
        return Sizes.of(parse(self.spec["scenario"]))

    def series(self) -> dict[str, np.ndarray]:
        """Per-slot arrays over the complete slots: x, x_des, u, cost, x_hat, Sigma, bad, r, V,
        bits_admitted (T, S), bits_offered (T, S)."""
        T, S = self.complete_slots, self.n_sensors
        n, m = self.sizes.n_x, self.sizes.n_u
        by = lambda prefix: {r.body["slot"]: r.body for r in self.topic(prefix) if 0 <= r.body.get("slot", -1) < T}
        truth, est = by("plant/truth"), by("fusion/estimate")
        noise, grant, queue = by("plant/noise"), by("rate/grant"), by("rate/queue")
        out = {
            "x": np.array([truth[t]["x"] for t in range(T)]).reshape(T, n),
            "x_des": np.array([truth[t]["x_des"] for t in range(T)]).reshape(T, n),
            "u": np.array([truth[t]["u"] for t in range(T)]).reshape(T, m),
            "cost": np.array([truth[t]["cost"] for t in range(T)]),
            "x_hat": np.array([est[t]["x_hat"] for t in range(T)]).reshape(T, n),
            "Sigma": np.array([est[t]["Sigma"] for t in range(T)]).reshape(T, n, n),
            "bad": np.array([noise[t]["bad"] if t in noise else [False] * S for t in range(T)]).reshape(T, S),
            "r": np.array([grant[t]["r"] if t in grant else [0] * S for t in range(T)]).reshape(T, S),
            "V": np.array([queue[t]["V"] if t in queue else np.nan for t in range(T)]),
        }
        admitted, offered = np.zeros((T, S)), np.zeros((T, S))
        for r in self.topic("link/rx/"):
            b = r.body
            if 0 <= b["origin_slot"] < T and b["status"] in ("ADMITTED", "TRUNCATED", "LOST", "IN_FLIGHT"):
                admitted[b["origin_slot"], b["sensor"]] = b["bits"]
        for r in (r for r in self.topic("sensor/") if r.topic.endswith("/tx")):
            b = r.body
            if 0 <= b.get("slot", -1) < T:
                offered[b["slot"], b["sensor"]] = b["bits"]
        out["bits_admitted"], out["bits_offered"] = admitted, offered
        return out


class _Prefix:
    """How many slots 0..n-1 have all been seen, holding only the slots seen ahead of n."""

    def __init__(self) -> None:
        self.n, self.ahead = 0, set()

    def add(self, slot: int) -> None:
        if slot >= self.n:
            self.ahead.add(slot)
        while self.n in self.ahead:
            self.ahead.remove(self.n)
            self.n += 1


# A slot with all three is complete; a slot whose control missed it (the plant coasted) needs none.
_COMPLETE = ("plant/truth", "fusion/estimate", "controller/u")


class Stream:
    """A recording read front to back once, one chunk (one slot) in memory at a time.

    The spec and metadata are read on opening (the recorder writes them first); iterating yields the
    messages. When iteration stops early, `truncated` says why and where, and `damaged` tells damage
    before the end (a CRC or decompression error with more data after it, or any error in a file that
    has its closing magic) from a clean cut of the tail (a killed run), which reading can only find at
    the very end of the file. `complete_slots` counts, as far as read, the slots whose truth, estimate
    and control (unless the truth says it missed the slot) are all in.
    """

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.size = self.path.stat().st_size
        self.truncated: str | None = None
        self.damaged = False
        self.metadata: dict[str, dict[str, str]] = {}
        self._channels: dict[int, str] = {}
        self._done = {k: _Prefix() for k in _COMPLETE}
        self._read = 0
        self._f = open(self.path, "rb")
        self._f.seek(max(0, self.size - len(MAGIC)))
        self._finished = self._f.read() == MAGIC and self.size > 2 * len(MAGIC)
        self._f.seek(0)
        # Lengths are bounded by the file's: a damaged length fails at once instead of allocating it.
        self._records = StreamReader(self._f, validate_crcs=True, record_size_limit=self.size).records
        self._early: list[Record] = []  # messages met before the run metadata (none in scc-net's files)
        self._gen = self._pull()
        for rec in self._gen:
            if rec is not None:
                self._early.append(rec)
            if "run" in self.metadata:
                break
        if "run" not in self.metadata:
            self._f.close()
            raise ValueError(f"{self.path}: not an scc-net recording (no run metadata could be read)")
        self.spec: dict = json.loads(self.metadata["run"]["spec"])

    @property
    def complete_slots(self) -> int:
        return min(p.n for p in self._done.values())

    def _pull(self) -> Iterator[Record | None]:
        """Records as they come (None for what is not a message); a read error ends them and is classified."""
        try:
            for rec in self._records:
                if isinstance(rec, Channel):
                    self._channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    r = Record(self._channels[rec.channel_id], rec.log_time, rec.publish_time, json.loads(rec.data))
                    self._read += 1
                    if r.topic in self._done and isinstance(r.body.get("slot"), int):
                        self._done[r.topic].add(r.body["slot"])
                        if r.topic == "plant/truth" and r.body.get("control_missed"):
                            self._done["controller/u"].add(r.body["slot"])
                    yield r
                    continue
                elif isinstance(rec, Metadata):
                    self.metadata[rec.name] = dict(rec.metadata)
                yield None
        except Exception as e:  # noqa: BLE001 - any damage ends reading; what was read stands
            at = self._f.tell()
            self.damaged = self._finished or at < self.size
            what = f"{type(e).__name__}: {e}".strip(": ")
            where = f"after {self._read} messages, at byte {at} of {self.size}"
            self.truncated = (f"damaged at slot {self.complete_slots} ({what}; {where})" if self.damaged
                              else f"{what} ({where})")
        finally:
            self._f.close()

    def __iter__(self) -> Iterator[Record]:
        yield from self._early
        self._early = []
        for rec in self._gen:
            if rec is not None:
                yield rec


def read(path: Path | str) -> Recording:
    """Read a whole MCAP recording into memory; a truncated or corrupt tail ends reading, not the program.
    (`Stream` reads one slot at a time, for long files.)"""
    stream = Stream(path)
    records = list(stream)
    return Recording(stream.path, stream.spec, stream.metadata, records, stream.truncated, stream.complete_slots,
                     stream.damaged)
