"""What every emulator service shares: the run spec, slot-ordered inboxes, the process harness.

A service is `setup(ctx) -> run`: `setup` builds its models and declares every
inbox it will read (before the node announces itself, so no early message is
missed), `run` is the async slot loop. `serve(name, setup)` parses the command
line (--spec FILE --credentials FILE [--sensor s] [--connect EP]), opens the Zenoh
node, calls setup, announces, waits for the launcher's start, runs, and exits on
the launcher's stop, SIGTERM or SIGINT, undeclaring everything. It also exits on
its own once the launcher's liveliness token has gone (`kill -9` of `scc-net run`),
so no service outlives its run and the recorder still closes its file. One process may host several
sensors (`--sensor 4,5,6,7`, a credentials file each): each is a service of its own, with its own session,
credentials and key space, on the process's one event loop.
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

from scc_net.emulator import dataflow, wire
from scc_net.emulator.messages import Sizes
from scc_net.core.rng import initial_state
from scc_net.core.scenario import Scenario, parse
from scc_net.emulator.security import Credentials, CredentialsError, load
from scc_net.emulator.transport import LEASE_MS, Node

LOCKSTEP_TIMEOUT = 60.0  # seconds a lockstep service waits for one message before giving up
# Seconds the launcher's token may be gone before we stop: a service resumed after a stop longer than the
# lease loses its sessions, and Zenoh reconnects at once or after 1 s, 3 s (measured: 6 ms, 1.01 s).
LAUNCHER_GRACE = 4.0
# A message is lost only when a stopped process's session lapses (the 1 s realtime lease) and is then gone for good: a
# reader that cannot go on without it asks its publisher again once it is this many seconds overdue.
RESEND_AFTER = 1.0
RESEND_EVERY = 0.25  # s between requests while it stays missing (the first may go out before a session is back)
NEED_POLL_S = 0.02  # how often a reader waiting for a needed message looks whether later ones came first
HISTORY_SLOTS = 36_000  # slots a publisher keeps to send again: an hour of the paper's 0.1 s slots
MAX_RESEND = 4_096  # messages one request is answered with; a longer gap asks again from where it got to
HEARTBEAT_S = 0.05  # a service's event loop ticks this often; a longer gap is time it was stopped or starved
# A service stopped this long may come back to a lapsed session (the realtime lease is 1 s): it publishes again what it
# put since just before the stop, once its router is back and again after each of Zenoh's reconnect backoffs.
LAPSE_S = 0.5
PUT_AGAIN_AFTER = (0.1, 1.5, 3.5)  # s after its session is new: once its declarations are through, then past backoffs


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
    sensors_per_process: int | None = None  # sensors one process hosts (None: `launcher.default_per_process`)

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


def needed_together(*inboxes: "Inbox") -> None:
    """Inboxes a reader needs together, slot by slot: one found lost asks again for all of them."""
    for box in inboxes:
        box.group = list(inboxes)


class Inbox:
    """Messages of one topic, handed out by slot: early ones wait, stale ones are counted and dropped.

    `slots`: the run's length. Only slots 0..slots (the last for after-run messages) can be early; a
    header naming any other slot is garbage, handed out as the current slot's so its reader counts it
    as malformed, instead of being held for a slot that never comes while the reader waits forever.
    """

    def __init__(self, node: Node, suffix: str, slots: int, asker: str | None = None):
        self.q = node.inbox(suffix)
        self.node, self.suffix, self.slots = node, suffix, slots
        self.asker = asker  # the reader's own topic prefix, under which it asks the publisher again
        self.early: dict[int, list[tuple[bytes, float]]] = {}
        self.stale = 0
        self.asked = 0  # requests to send again
        self.group: list[Inbox] = []  # inboxes a reader needs together (`needed_together`)
        self._asked_at: dict[int, float] = {}

    def ask(self, slot: int, with_group: bool = True) -> None:
        """Ask the publisher to send this topic again from `slot` on (at most once per RESEND_EVERY per slot),
        and the other inboxes of its `group`: what made one lose a message (a lapsed session) lost theirs too."""
        now = time.time()
        if self.asker is None or now - self._asked_at.get(slot, -RESEND_EVERY) < RESEND_EVERY:
            return
        self._asked_at = {slot: now}
        self.asked += 1
        self.node.put(f"{self.asker}/resend", wire.encode_json(slot, {"topic": self.suffix, "from": slot}))
        for other in self.group if with_group else ():
            if other is not self:
                other.ask(slot, with_group=False)

    async def need(self, slot: int, timeout: float | None = None) -> tuple[bytes, float]:
        """The message for `slot` however late it comes, for a reader whose state cannot go on without it
        (a decoder's codewords): once later ones have come first, or it is RESEND_AFTER s overdue, its
        publisher is asked for it again, every RESEND_EVERY s until it comes.
        `timeout`: seconds to give up after (None: wait as long as the run lasts)."""
        start = time.time()
        while True:
            got = await self.get(slot, time.time() + NEED_POLL_S, late_ok=True)
            if got is not None:
                return got
            now = time.time()
            if timeout is not None and now - start > timeout:
                raise TimeoutError(f"no message on {self.suffix} for slot {slot} within {timeout:.0f} s")
            if now - start > RESEND_AFTER or any(k > slot for k in self.early):  # later ones came first: lost
                self.ask(slot)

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
        for old in [k for k in self.early if k < slot]:  # copies sent again of what was handed out already
            del self.early[old]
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
                    held = self.early.setdefault(s, [])
                    if all(data != d for d, _ in held):  # a copy sent again is the same message
                        held.append((data, t_rx))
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

    history: "History | None" = None
    _sizes: Sizes | None = None

    def inbox(self, suffix: str) -> Inbox:
        """Slot-ordered messages of `suffix`; the reader may ask their publisher to send them again."""
        return Inbox(self.node, suffix, self.spec.slots, dataflow.own_tree(self.node.name))

    def keep(self, *prefixes: str) -> "History":
        """Publish through the returned history the topics under `prefixes`, which readers cannot do without
        (a decoder's codewords, its acknowledgements): it sends them again when a reader asks."""
        self.history = History(self.node, prefixes)
        return self.history

    @property
    def sizes(self) -> Sizes:
        """The message sizes of this run's scenario."""
        if self._sizes is None:
            self._sizes = Sizes.of(self.scn)
        return self._sizes

    @property
    def need_timeout(self) -> float | None:
        """How long a reader waits for a message it cannot do without: lockstep gives up (and says where)
        after LOCKSTEP_TIMEOUT; realtime waits as long as the run lasts (a stalled publisher resumes)."""
        return None if self.realtime else LOCKSTEP_TIMEOUT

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
        """The known initial state (x̂_0|0 = x_0, paper), as a (1, n_x) tensor."""
        return torch.as_tensor(initial_state(self.scn, self.spec.seed, 0)).unsqueeze(0)

    def x_des0(self) -> torch.Tensor:
        """The references at t = 0 (`Plant.x_des0`), (1, n_x)."""
        return self.scn.plant().x_des0(self.x0())


Setup = Callable[["Context"], Callable[[], Awaitable[None]]]


class History:
    """A publisher's messages on the topics readers cannot do without, by slot, to send again on request."""

    def __init__(self, node: Node, prefixes: tuple[str, ...]):
        self.node, self.prefixes = node, prefixes
        self.kept: dict[str, dict[int, bytes]] = {}
        self.resent = 0

    def put(self, topic: str, data: bytes) -> None:
        self.node.put(topic, data)
        if topic.startswith(self.prefixes):
            kept = self.kept.setdefault(topic, {})
            slot = wire.parse_header(data)[1]
            kept[slot] = data
            kept.pop(slot - HISTORY_SLOTS, None)

    def answer(self, data: bytes) -> None:
        """One request (`<reader>/resend`: topic, from slot): that topic's messages from there, in slot order."""
        try:
            req = wire.decode_json(data)[1]
            kept, first = self.kept.get(str(req["topic"]), {}), int(req["from"])
        except (wire.WireError, KeyError, TypeError, ValueError):
            return
        for slot in sorted(k for k in kept if k >= first)[:MAX_RESEND]:
            self.node.put(req["topic"], kept[slot])
            self.resent += 1


class Health:
    """The longest time this service stood still (SIGSTOP, a starved CPU), and when; after one long enough
    for its session to lapse, it publishes again what it put since just before it."""

    def __init__(self, node: Node | None = None) -> None:
        self.node = node
        self.frozen_s, self.frozen_at = 0.0, None
        self.put_again = 0  # messages it published again after coming back from a stop
        self._again: set[asyncio.Task] = set()

    async def watch(self) -> None:
        loop = asyncio.get_running_loop()
        last, cpu = loop.time(), time.process_time()
        while True:
            await asyncio.sleep(HEARTBEAT_S)
            now, now_cpu = loop.time(), time.process_time()
            # Time the process could not run (stopped, or starved of a core); a loop busy working through a
            # backlog ticks late too, but uses the CPU all the while.
            gap = now - last - HEARTBEAT_S - (now_cpu - cpu)
            cpu = now_cpu
            if gap > self.frozen_s:
                self.frozen_s, self.frozen_at = gap, time.time() - gap
            if gap > LAPSE_S and self.node is not None:
                task = asyncio.create_task(self._publish_again(time.time() - gap - 2 * HEARTBEAT_S))
                self._again.add(task)
                task.add_done_callback(self._again.discard)
            last = now

    async def _publish_again(self, since: float) -> None:
        """What this service published since `since` (just before its stop), again, once its session is new (a
        transport opened since then), and again after Zenoh's reconnect backoffs: readers drop copies. A
        session that did not lapse lost nothing and gets none: 128 sensors starved of two cores for half a
        second at a time, each putting its last seconds again, kept a lockstep run busy with copies until it
        stalled."""
        back = time.time()
        while self.node.opened_at < since:
            if time.time() - back >= LAUNCHER_GRACE:
                return
            await asyncio.sleep(0.01)
        new = time.time()
        for after in PUT_AGAIN_AFTER:
            await asyncio.sleep(max(0.0, new + after - time.time()))
            self.put_again += self.node.put_again(since)

    def report(self, ctx: "Context", counters: dict) -> bytes:
        """`<service>/health`: the longest freeze, the slot it began in (realtime), and the service's counters."""
        at = None if self.frozen_at is None or not ctx.realtime else int((self.frozen_at - ctx.t0) // ctx.spec.period)
        return wire.encode_json(ctx.spec.slots, {"frozen_s": round(self.frozen_s, 3), "frozen_at_slot": at,
                                                 "put_again": self.put_again, **counters})


class ServiceError(Exception):
    """A failure the service can say in one line (a full disk, a file it cannot write): `serve` exits with that
    line, which the launcher shows as the service's last, instead of a traceback excerpt."""


def serve(name: str, setup: Setup, per_sensor: bool = False) -> None:
    ap = argparse.ArgumentParser(prog=f"python -m services.{name}", description=f"scc-net {name} service")
    ap.add_argument("--spec", required=True, type=Path, help="run spec JSON written by `scc-net run`")
    if per_sensor:
        ap.add_argument("--sensor", required=True, metavar="s[,s...]",
                        help="sensor index s, or several (one process hosting each as a service of its own: its "
                             "own session, credentials and key space)")
    ap.add_argument("--credentials", required=True, type=Path, metavar="FILE", action="append",
                    help="this service's credentials for the run (mode 0600), from the launcher or `replay`; one "
                         "per sensor, in --sensor's order")
    ap.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to (default: the launcher's, from the spec)")
    ap.add_argument("--standalone", action="store_true",
                    help="wait only for a launcher (e.g. `scc-net replay`), not for the run's other services")
    args = ap.parse_args()
    torch.set_num_threads(1)  # batch-1 work; leave the other core to Zenoh and the other services
    spec = RunSpec.load(args.spec)
    sensors = _sensor_list(ap, args.sensor) if per_sensor else [None]
    if len(args.credentials) != len(sensors):
        ap.error(f"--credentials: expected {len(sensors)} (one per sensor), got {len(args.credentials)}")
    names = [f"{name}-{s}" if per_sensor else name for s in sensors]
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {spec.run_id} %(name)s %(levelname)s %(message)s")
    hosted = []
    for node_name, s, path in zip(names, sensors, args.credentials):
        try:
            hosted.append((node_name, s, load(path, spec.run_id, node_name)))
        except CredentialsError as e:
            sys.exit(f"{node_name}: {e}")
    try:
        asyncio.run(_host(setup, spec, hosted, args.connect or spec.connect, args.standalone))
    except KeyboardInterrupt:
        pass
    except ServiceError as e:
        sys.exit(str(e))
    except _Failed:
        sys.exit(1)


def _sensor_list(ap: argparse.ArgumentParser, text: str) -> list[int]:
    try:
        sensors = [int(v) for v in text.split(",")]
    except ValueError:
        ap.error(f"--sensor: expected sensor indices s[,s...], got {text!r}")
    if len(set(sensors)) != len(sensors) or min(sensors) < 0:
        ap.error(f"--sensor: expected distinct indices of 0 or more, got {text!r}")
    return sensors


async def _host(setup: Setup, spec: RunSpec, hosted: list, connect, standalone: bool) -> None:
    """Every service this process hosts, side by side on one event loop; a signal, or the launcher's stop, stops
    them all, and one that fails fails the process (the launcher then fails the run, naming it)."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    scn = spec.scn()  # once for all it hosts: parsing checks the scene, which is not free at many sensors
    await asyncio.gather(*(_named(n, setup, spec, scn, s, c, connect, logging.getLogger(n), stop, standalone)
                           for n, s, c in hosted))


class _Failed(Exception):
    """A hosted service failed; its traceback is in the log, under its name."""


async def _named(name: str, *args) -> None:
    try:
        await _main(name, *args)
    except ServiceError as e:
        raise ServiceError(f"{name}: {e}") from e
    except Exception as e:
        logging.getLogger(name).exception("failed")
        raise _Failed(name) from e


async def _main(name: str, setup: Setup, spec: RunSpec, scn: Scenario, sensor: int | None, credentials: Credentials,
                connect, log, stop: asyncio.Event, standalone: bool = False) -> None:
    """announce -> wait for start -> body -> wait for stop; a stop (ctl or signal) ends any phase at once."""
    node = Node(spec.run_id, name, credentials, connect=connect, lease_ms=LEASE_MS[spec.mode])
    ctx = Context(spec, scn, node, log, sensor)
    ctl = node.inbox("ctl")
    body = setup(ctx)
    started = asyncio.Event()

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

    health = Health(node)

    requests = node.inbox("**/resend") if ctx.history is not None else None  # declared before announcing

    async def answer_resends() -> None:
        while requests is not None:
            _, data, _, _ = await requests.get()
            ctx.history.answer(data)

    async def lifecycle() -> None:
        peers = {"launcher"} if standalone else set(dataflow.node_names(scn.S, spec.record is not None)) | {"launcher"}
        await node.announce(peers - {name})
        log.info("ready (pid %d)", os.getpid())  # which process is which, for whoever has to signal one
        await started.wait()
        watch = asyncio.create_task(health.watch())
        try:
            counters = await body() or {}
        finally:
            watch.cancel()
        if name != "recorder":  # the recorder's body runs until stop; its word is recorder/stats
            node.put(f"{dataflow.own_tree(name)}/health", health.report(ctx, counters))
        log.info("done")
        # Stay until the launcher says stop, so late readers still get our messages.
        await asyncio.wait_for(stop.wait(), LOCKSTEP_TIMEOUT)

    tasks = [asyncio.create_task(c) for c in (lifecycle(), stop.wait(), read_ctl(), watch_launcher(),
                                              answer_resends())]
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
