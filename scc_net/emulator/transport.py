"""Zenoh transport for the emulator: one `Node` per process.

A star on explicit endpoints: the launcher is the run's router, the only node that
listens, and every service is its client (`scc_net.emulator.security`: each session proves it
holds the run's credentials, and the router lets each service publish only its own
keys). Multicast scouting is off by default, so runs on one machine never leak onto a
network.
Zenoh has no async API: subscriber callbacks hand payload bytes to the asyncio
loop with `call_soon_threadsafe`. Publishers block rather than drop under
congestion, so lockstep runs lose nothing.

Readiness: a node declares all its subscribers, then a liveliness token
`alive/<name>`; once it has seen the `alive` tokens of every peer it expects, the
subscribers of those peers are known to the router (declarations travel before the
token on the same link), and it declares `ready/<name>`. The launcher starts the
run when every node is ready.
"""
from __future__ import annotations

import asyncio
import json
import re
import time
from collections import deque
from pathlib import Path
from typing import Iterable

import zenoh

from scc_net.emulator.security import Credentials, write_private

ROOT = "scc"
CONNECT_TIMEOUT_MS = 30_000  # a client started before its router (replay's standalone services) keeps trying this long
# How long a silent peer's session lives. Realtime: 1 s, so that a hung service's liveliness lapses in a second
# (its slots count as missed, and a stopped one comes back to a rebuilt session). Lockstep waits for whoever is
# slow anyway, and there a router starved of the CPU for over a second (S = 256 sensors on 2 cores, start-up)
# would drop every session at once: Zenoh's own 10 s.
LEASE_MS = {"realtime": 1_000, "lockstep": 10_000}
# Seconds of its own publications a node can put again: a process stopped past the lease comes back to a
# lapsed session, and what it publishes before Zenoh has reconnected (6 ms or 1 s later, measured) is lost.
RECENT_S = 10.0


class TransportError(RuntimeError):
    """A Zenoh session that could not be opened, said in one line naming its endpoints."""


def _reason(e: Exception) -> str:
    """zenoh's error text on one line, without its Rust source locations."""
    return " ".join(re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(e)).split())


def zenoh_config(credentials: Credentials, prefix: str, listen: Iterable[str] = (), connect: Iterable[str] = (),
                 multicast: bool = False, connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
                 lease_ms: int = LEASE_MS["realtime"]) -> zenoh.Config:
    """A router (the launcher's credentials) or a client session of the run under `prefix`."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"' if credentials.router else '"client"')
    cfg.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    if credentials.router:
        cfg.insert_json5("scouting/delay", "0")  # no one to scout for: open now, not after 500 ms
    else:
        cfg.insert_json5("connect/timeout_ms", str(connect_timeout_ms))
        cfg.insert_json5("connect/retry", json.dumps({"period_init_ms": 10, "period_max_ms": 250,
                                                       "period_increase_factor": 2}))
    for key, value in credentials.zenoh(prefix).items():
        cfg.insert_json5(key, value)
    listen, connect = list(listen), list(connect)
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("transport/link/tx/lease", str(lease_ms))
    # Every sample carries its publisher's clock (HLC): the recorder's publish_time.
    cfg.insert_json5("timestamping/enabled", "true")
    return cfg


def write_router_config(router: Credentials, prefix: str, listen: list[str], path: Path,
                        lease_ms: int = LEASE_MS["realtime"]) -> None:
    """The very configuration the launcher would run the run's router with, for `zenohd -c path` (mode 0600)."""
    write_private(path, str(zenoh_config(router, prefix, listen=listen, lease_ms=lease_ms)))


def _post(loop: asyncio.AbstractEventLoop, fn, *args) -> None:
    """Hand a Zenoh callback's work to the loop; one that lands after the loop closed (a peer's token going
    as the session closes) has no one left to tell, and is dropped rather than printed as a traceback."""
    try:
        loop.call_soon_threadsafe(fn, *args)
    except RuntimeError:
        if not loop.is_closed():
            raise


class Node:
    """A service's session under scc/<run-id>/: publishers, asyncio inboxes, liveliness."""

    def __init__(self, run_id: str, name: str, credentials: Credentials, listen: Iterable[str] = (),
                 connect: Iterable[str] = (), multicast: bool = False, connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
                 lease_ms: int = LEASE_MS["realtime"]):
        self.run_id, self.name = run_id, name
        self.prefix = f"{ROOT}/{run_id}"
        listen, connect = list(listen), list(connect)
        try:
            self.session = zenoh.open(zenoh_config(credentials, self.prefix, listen, connect, multicast,
                                                   connect_timeout_ms, lease_ms))
        except zenoh.ZError as e:  # a port in use, a malformed endpoint: one line, not zenoh's traceback
            eps = ", ".join([f"listen {ep}" for ep in listen] + [f"connect {ep}" for ep in connect]) or "no endpoints"
            raise TransportError(f"{name}: cannot open a Zenoh session ({eps}): {_reason(e)}") from None
        self.loop = asyncio.get_running_loop()
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: list = []
        self._tokens: list = []
        self._alive: set[str] = set()
        self._ready: set[str] = set()
        self._live_changed = asyncio.Event()
        self._recent: deque[tuple[float, str, bytes]] = deque()  # (time, suffix, payload) of the last RECENT_S
        self.opened_at = 0.0  # when a transport (a session to the router, or a peer) last opened
        self._subs.append(self.session.info.declare_transport_events_listener(self._on_transport, history=True))
        self._subs.append(self.session.liveliness().declare_subscriber(
            f"{self.prefix}/alive/**", self._on_live(self._alive), history=True))
        self._subs.append(self.session.liveliness().declare_subscriber(
            f"{self.prefix}/ready/**", self._on_live(self._ready), history=True))

    def key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    # ------------------------------------------------------------ publish / subscribe

    def put(self, suffix: str, data: bytes) -> None:
        pub = self._pubs.get(suffix)
        if pub is None:
            pub = self._pubs[suffix] = self.session.declare_publisher(
                self.key(suffix), congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE, express=True)
        pub.put(data)
        now = time.time()
        self._recent.append((now, suffix, data))
        while self._recent[0][0] < now - RECENT_S:
            self._recent.popleft()

    def put_again(self, since: float) -> int:
        """Publish again everything put since `since` (wall clock), in its order; how many."""
        again = [(suffix, data) for t, suffix, data in self._recent if t >= since]
        for suffix, data in again:
            self._pubs[suffix].put(data)
        return len(again)

    def _on_transport(self, event) -> None:
        if event.kind == zenoh.SampleKind.PUT:  # opened (DELETE: closed)
            self.opened_at = time.time()

    def inbox(self, suffix: str) -> asyncio.Queue:
        """A queue of (key, payload bytes, receive time, publish time) for every sample under `suffix`."""
        q: asyncio.Queue = asyncio.Queue()
        loop = self.loop

        def on_sample(sample: zenoh.Sample) -> None:
            t_rx = time.time()
            t_pub = sample.timestamp.get_time().timestamp() if sample.timestamp is not None else t_rx
            item = (str(sample.key_expr), sample.payload.to_bytes(), t_rx, t_pub)
            _post(loop, q.put_nowait, item)

        self._subs.append(self.session.declare_subscriber(self.key(suffix), on_sample))
        return q

    # ------------------------------------------------------------ liveliness

    def _on_live(self, names: set[str]):
        loop = self.loop

        def cb(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr).split("/", 3)[3]
            _post(loop, self._set_live, names, name, sample.kind == zenoh.SampleKind.PUT)

        return cb

    def _set_live(self, names: set[str], name: str, up: bool) -> None:
        (names.add if up else names.discard)(name)
        self._live_changed.set()

    async def _wait(self, names: set[str], expected: set[str], timeout: float, what: str) -> None:
        deadline = self.loop.time() + timeout
        while not expected <= names:
            self._live_changed.clear()
            left = deadline - self.loop.time()
            if left <= 0:
                raise TimeoutError(f"{self.name}: not {what} after {timeout:.0f} s: {', '.join(sorted(expected - names))}")
            try:
                await asyncio.wait_for(self._live_changed.wait(), left)
            except asyncio.TimeoutError:
                pass

    async def announce(self, peers: Iterable[str], timeout: float = 60.0) -> None:
        """Declare `alive`, wait for every peer's `alive`, then declare `ready` (see module doc)."""
        self._tokens.append(self.session.liveliness().declare_token(self.key(f"alive/{self.name}")))
        await self._wait(self._alive, set(peers), timeout, "seen alive")
        self._tokens.append(self.session.liveliness().declare_token(self.key(f"ready/{self.name}")))

    async def wait_ready(self, names: Iterable[str], timeout: float = 60.0) -> None:
        await self._wait(self._ready, set(names), timeout, "ready")

    def alive(self) -> set[str]:
        return set(self._alive)

    async def wait_gone(self, name: str, grace: float) -> None:
        """Return once `name`, seen alive, has stayed gone for `grace` s: its process died (a killed
        process's token goes in milliseconds) or hung past the lease; a lapse it recovers from is no exit."""
        seen, gone_at = False, None
        while True:
            self._live_changed.clear()
            if name in self._alive:
                seen, gone_at = True, None
            elif seen and gone_at is None:
                gone_at = self.loop.time()
            left = None if gone_at is None else gone_at + grace - self.loop.time()
            if left is not None and left <= 0:
                return
            try:
                await asyncio.wait_for(self._live_changed.wait(), left)
            except asyncio.TimeoutError:
                pass

    def close(self) -> None:
        for t in self._tokens:
            t.undeclare()
        for s in self._subs:
            s.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        self.session.close()
