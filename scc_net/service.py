"""What every emulator service shares: the run spec, slot-ordered inboxes, the process harness.

A service is `setup(ctx) -> run`: `setup` builds its models and declares every
inbox it will read (before the node announces itself, so no early message is
missed), `run` is the async slot loop. `serve(name, setup)` parses the command
line (--spec FILE --credentials FILE [--sensor s] [--connect EP]), opens the Zenoh
node, calls setup, announces, waits for the launcher's start, runs, and exits on
the launcher's stop, SIGTERM or SIGINT, undeclaring everything. It also exits on
its own once the launcher's liveliness token has gone (`kill -9` of `scc-net run`),
so no service outlives its run and the recorder still closes its file.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Awaitable, Callable

import torch

from . import wire
from .rng import initial_state
from .scenario import Scenario, parse
from .security import Credentials, CredentialsError, load
from .transport import Node

LOCKSTEP_TIMEOUT = 60.0  # seconds a lockstep service waits for one message before giving up
# Seconds the launcher's token may be gone before we stop: a service resumed after a stop longer than the
# lease loses its sessions, and Zenoh reconnects at once or after 1 s, 3 s (measured: 6 ms, 1.01 s).
LAUNCHER_GRACE = 4.0


@dataclass
class RunSpec:
    """Everything a service needs to know about a run (written as JSON by the launcher)."""

    run_id: str
    scenario: dict  # the parsed TOML document
    scheme: str
    policy: str | None
    rate: int | None
    budget: float | None
    slots: int
    seed: int
    mode: str = "lockstep"  # lockstep | realtime
    time_scale: float = 1.0  # realtime: slot period = dt * time_scale seconds
    deadline: float = 0.5  # realtime: fraction of the period a codeword has to cross the link
    connect: list[str] = field(default_factory=list)
    faults: dict[str, str] = field(default_factory=dict)  # sensor index -> garbage | over-budget | slow:SECONDS | late:P
    over_budget: str = "drop"  # drop | truncate (prefix-decodable codecs only)
    record: str | None = None  # MCAP path: the recorder service runs when set
    models: str | None = None  # checkpoint folder of the learned schemes (None: the shipped models/)

    def scn(self) -> Scenario:
        return parse(self.scenario)

    @property
    def period(self) -> float:
        return float(self.scenario.get("dt", 0.1)) * self.time_scale

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=1))

    @classmethod
    def load(cls, path: Path) -> "RunSpec":
        return cls(**json.loads(Path(path).read_text()))


def service_names(n_sensors: int, record: bool = False) -> list[str]:
    names = ["plant", *[f"sensor-{s}" for s in range(n_sensors)], "link", "fusion", "controller", "rate_agent"]
    return names + ["recorder"] if record else names


class Inbox:
    """Messages of one topic, handed out by slot: early ones wait, stale ones are counted and dropped.

    `slots`: the run's length. Only slots 0..slots (the last for after-run messages) can be early; a
    header naming any other slot is garbage, handed out as the current slot's so its reader counts it
    as malformed, instead of being held for a slot that never comes while the reader waits forever.
    """

    def __init__(self, node: Node, suffix: str, slots: int):
        self.q = node.inbox(suffix)
        self.suffix = suffix
        self.slots = slots
        self.early: dict[int, list[tuple[bytes, float]]] = {}
        self.stale = 0

    async def _next(self, slot: int, deadline: float | None) -> tuple[str, bytes, float, float] | None:
        try:
            return self.q.get_nowait()
        except asyncio.QueueEmpty:
            pass
        timeout = LOCKSTEP_TIMEOUT if deadline is None else deadline - time.time()
        if timeout <= 0:
            return None
        try:
            async with asyncio.timeout(timeout):  # no extra task per message, unlike wait_for
                return await self.q.get()
        except TimeoutError:
            if deadline is None:
                raise TimeoutError(f"no message on {self.suffix} for slot {slot} within {LOCKSTEP_TIMEOUT:.0f} s") from None
            return None

    async def get(self, slot: int, deadline: float | None = None,
                  late_ok: bool = False) -> tuple[bytes, float] | None:
        """The next message for `slot`, or None if none arrived by `deadline` (wall clock).

        A message is judged by its arrival time, not by when this service gets
        round to reading it (unless `late_ok`: one that came after the deadline, but before this read, is
        still handed out). An unparseable message, or one for a slot outside the run, counts as the
        current slot's.
        """
        while True:
            if self.early.get(slot):
                data, t_rx = self.early[slot].pop(0)
            else:
                item = await self._next(slot, deadline)
                if item is None:
                    return None
                _, data, t_rx, _ = item
                try:
                    s = wire.parse_header(data)[1]
                except wire.WireError:
                    s = slot
                if s > self.slots:
                    s = slot
                if s > slot:
                    self.early.setdefault(s, []).append((data, t_rx))
                    continue
                if s < slot:
                    self.stale += 1
                    continue
            if deadline is not None and t_rx > deadline and not late_ok:
                self.stale += 1
                return None
            return data, t_rx


@dataclass
class Context:
    spec: RunSpec
    scn: Scenario
    node: Node
    log: logging.Logger
    sensor: int | None
    t0: float = 0.0  # realtime: wall-clock start of slot 0

    def inbox(self, suffix: str) -> Inbox:
        return Inbox(self.node, suffix, self.spec.slots)

    @property
    def realtime(self) -> bool:
        return self.spec.mode == "realtime"

    def tick(self, t: int) -> float:
        """Wall-clock start of slot t (realtime)."""
        return self.t0 + t * self.spec.period

    def grant_deadline(self, t: int) -> float | None:
        """How long the shim and fusion wait for slot t's grant: to the end of the next slot in realtime, as
        under load a grant can come after the codewords it rules (a wait to t + 1 made them over budget)."""
        return self.tick(t + 2) if self.realtime else None

    def x0(self) -> torch.Tensor:
        """The known initial state (x̂_0|0 = x_0, paper), as a (1, 8) tensor."""
        return torch.as_tensor(initial_state(self.scn, self.spec.seed, 0)).unsqueeze(0)


Setup = Callable[["Context"], Callable[[], Awaitable[None]]]


class ServiceError(Exception):
    """A failure the service can say in one line (a full disk, a file it cannot write): `serve` exits with that
    line, which the launcher shows as the service's last, instead of a traceback excerpt."""


def serve(name: str, setup: Setup, per_sensor: bool = False) -> None:
    ap = argparse.ArgumentParser(prog=f"python -m services.{name}", description=f"scc-net {name} service")
    ap.add_argument("--spec", required=True, type=Path, help="run spec JSON written by `scc-net run`")
    if per_sensor:
        ap.add_argument("--sensor", required=True, type=int, help="sensor index s")
    ap.add_argument("--credentials", required=True, type=Path, metavar="FILE",
                    help="this service's credentials for the run (mode 0600), from the launcher or `replay`")
    ap.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to (default: the launcher's, from the spec)")
    ap.add_argument("--standalone", action="store_true",
                    help="wait only for a launcher (e.g. `scc-net replay`), not for the run's other services")
    args = ap.parse_args()
    torch.set_num_threads(1)  # batch-1 work; leave the other core to Zenoh and the other services
    spec = RunSpec.load(args.spec)
    sensor = args.sensor if per_sensor else None
    node_name = f"{name}-{sensor}" if per_sensor else name
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {spec.run_id} {node_name} %(levelname)s %(message)s")
    log = logging.getLogger(node_name)
    try:
        credentials = load(args.credentials, spec.run_id, node_name)
    except CredentialsError as e:
        sys.exit(f"{node_name}: {e}")
    try:
        asyncio.run(_main(node_name, setup, spec, sensor, credentials, args.connect or spec.connect, log,
                          args.standalone))
    except KeyboardInterrupt:
        pass
    except ServiceError as e:
        sys.exit(f"{node_name}: {e}")
    except Exception:
        log.exception("failed")
        sys.exit(1)


async def _main(name: str, setup: Setup, spec: RunSpec, sensor: int | None, credentials: Credentials, connect,
                log, standalone: bool = False) -> None:
    """announce -> wait for start -> body -> wait for stop; a stop (ctl or signal) ends any phase at once."""
    scn = spec.scn()
    node = Node(spec.run_id, name, credentials, connect=connect)
    ctx = Context(spec, scn, node, log, sensor)
    ctl = node.inbox("ctl")
    body = setup(ctx)
    loop = asyncio.get_running_loop()
    started, stop = asyncio.Event(), asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)

    async def read_ctl() -> None:
        while True:
            _, data, _, _ = await ctl.get()
            try:
                msg = wire.decode_json(data)[1]
            except wire.WireError:
                continue
            if msg.get("cmd") == "start" and not started.is_set():
                ctx.t0 = float(msg.get("t0", time.time()))
                started.set()
            elif msg.get("cmd") == "stop":
                stop.set()

    async def watch_launcher() -> None:
        """A killed launcher (even by kill -9) sends no stop: its liveliness token going is the stop."""
        await node.wait_gone("launcher", LAUNCHER_GRACE)
        log.warning("the launcher is gone: stopping")
        stop.set()

    async def lifecycle() -> None:
        peers = {"launcher"} if standalone else set(service_names(scn.S, spec.record is not None)) | {"launcher"}
        await node.announce(peers - {name})
        log.info("ready (pid %d)", os.getpid())  # which process is which, for whoever has to signal one
        await started.wait()
        await body()
        log.info("done")
        # Stay until the launcher says stop, so late readers still get our messages.
        await asyncio.wait_for(stop.wait(), LOCKSTEP_TIMEOUT)

    tasks = [asyncio.create_task(c) for c in (lifecycle(), stop.wait(), read_ctl(), watch_launcher())]
    life, stopper = tasks[:2]
    try:
        await asyncio.wait([life, stopper], return_when=asyncio.FIRST_COMPLETED)
        for t in tasks:
            t.cancel()
        # Let the body clean up (the recorder closes its file), and re-raise a real failure.
        results = await asyncio.gather(*tasks, return_exceptions=True)
        if isinstance(results[0], Exception) and not isinstance(results[0], asyncio.TimeoutError):
            raise results[0]
        if not life.done() or stop.is_set():
            log.info("stopped")
    finally:
        node.close()


def as_batch(a: Any) -> torch.Tensor:
    """A numpy vector as a (1, n) float64 tensor."""
    return torch.as_tensor(a, dtype=torch.float64).reshape(1, -1)


def warm_up(codec, x0: torch.Tensor) -> None:
    """One throwaway encode/decode, so the first real slot does not pay torch's lazy start-up."""
    enc, dec = codec.init_state(x0)
    w = torch.ones(1, codec.n_y, dtype=torch.float64)
    r = torch.tensor([1])
    q, _ = codec.encode(torch.zeros(1, codec.n_y, dtype=torch.float64), w, r, enc)
    codec.decode(q, w, r, dec)
