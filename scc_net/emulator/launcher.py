"""The launcher behind `scc-net run`: spawns every service as a process, runs, collects, shuts down.

It is the run's Zenoh router: it listens on a loopback endpoint that every service
connects to with its own credentials for the run (`scc_net.emulator.security`), waits until
all services are ready (`scc_net.emulator.transport`), sends start, watches the truth,
estimate, observation and codeword streams to compute the same metrics as
`scc-net sim`, then sends stop and reaps every process (also on Ctrl-C, SIGTERM or
SIGHUP, when a service exits early or a lockstep run stalls; killed outright, its
services stop on their own). Logs: <out>/<run-id>/logs/<service>.log, each line
with the run id.
"""
from __future__ import annotations

import asyncio
import hashlib
import os
import secrets
import shlex
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from scc_net.core.ports import free_port
from scc_net.emulator import capacity, dataflow, messages, security
from scc_net.emulator import wire
from scc_net.core.scenario import Scenario
from scc_net.emulator.service import RunSpec
from scc_net.emulator.shim import Once
from scc_net.core.sim import Rollout, metrics, slot_errors
from scc_net.emulator.spawn import Service
from scc_net.emulator.transport import LEASE_MS, ROOT, Node, write_router_config

READY_TIMEOUT = 120.0  # 9 Python processes importing torch on 2 cores take a while
# Lockstep: seconds without any message before the run is declared stalled; below the services' own
# LOCKSTEP_TIMEOUT, so the launcher names the service waited on before a waiting one gives up.
STALL_TIMEOUT = 30.0
SENSOR_PROCESSES_PER_CORE = 4  # by default; past it sensors share processes (`default_per_process`)
REALTIME_GRACE = 5.0  # realtime: seconds after the last slot's end that late services still have to report
START_MARGIN = 0.5  # seconds between start and slot 0, so realtime slot 0 is not a cold start
ROUTER_WAIT_S = 300  # --zenohd: how long the launcher waits for the user to start the run's router


def new_run_id(scheme: str, seed: int) -> str:
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{scheme}-s{seed}-{secrets.token_hex(2)}"


def processes(names: list[str], per_process: int, external: list[str]) -> dict[str, list[str]]:
    """The processes the launcher starts, each with the services it hosts: one each, but a per-sensor service's
    nodes `per_process` to a process, in index order (`sensors-4-7` hosts sensor-4 .. sensor-7)."""
    out: dict[str, list[str]] = {}
    for svc in dataflow.SERVICES:
        mine = [n for n in names if n not in external and dataflow.service(n) is svc]
        if not svc.per_sensor or per_process == 1:
            out.update({n: [n] for n in mine})
            continue
        for i in range(0, len(mine), per_process):
            group = mine[i:i + per_process]
            first, last = (dataflow.sensor_index(n) for n in (group[0], group[-1]))
            out[group[0] if len(group) == 1 else f"{svc.name}s-{first}-{last}"] = group
    return out


def command(spec_path: Path, hosted: list[str], keys: Path) -> list[str]:
    """The command line of a process hosting the services `hosted` (one service's nodes); `keys`: the folder
    of the run's credentials (`security.issue`)."""
    svc = dataflow.service(hosted[0])
    own = ["--sensor", ",".join(str(dataflow.sensor_index(n)) for n in hosted)] if svc.per_sensor else []
    creds = [a for n in hosted for a in ("--credentials", str(keys / f"{n}.json"))]
    return [sys.executable, "-m", svc.module, *own, "--spec", str(spec_path), *creds]


def default_per_process(n_sensors: int, cores: int | None = None) -> int:
    """Sensors to a process by default: one each up to 4 processes a core, then as many as keep it at that. A
    process each costs its interpreter, its Zenoh runtime and their switching; more processes than that buy no
    parallelism on `cores` cores (`bench/emulator.py --per-process`)."""
    cores = cores or os.cpu_count() or 1
    return max(1, -(-n_sensors // (SENSOR_PROCESSES_PER_CORE * cores)))


REPORTERS = {"link", "plant", "fusion"}  # services that send their counters after their last slot
# The recorder's counters come once its file holds the whole run: the launcher stops nothing before.
RECORDER = dataflow.RECORDER


@dataclass
class _Slot:
    """One slot's pieces, held only until the slot is folded into the sums."""

    truth: messages.Truth | None = None
    x_hat: np.ndarray | None = None
    obs: dict[int, np.ndarray] = field(default_factory=dict)
    tx: dict[int, bytes] = field(default_factory=dict)  # payloads of the codewords as sent (b"" if malformed)
    rx: dict[int, tuple[int, wire.RxStatus]] = field(default_factory=dict)  # bits, status
    decoded: dict[int, messages.Decoded] = field(default_factory=dict)
    grant: bool = False  # seen, only to name the service a stalled run waits on
    u: bool = False


def _span(ks: list[int]) -> str:
    """Sensor indices for a message: "3", "3, 17" or, for more than four, "3, 17, ... (12 of them)"."""
    shown = ", ".join(map(str, ks[:4]))
    return shown if len(ks) <= 4 else f"{shown}, ... ({len(ks)} of them)"


@dataclass
class Collected:
    """What the launcher hears, reduced as it arrives to the running sums the metrics need.

    Slot t is folded into the sums, in slot order, once all its messages are in (its delayed codewords'
    ŷ come d slots later), and then forgotten: memory holds the slots still in flight, not the run.
    Messages for slots outside 0..slots-1 or already folded are ignored: the link counts garbage.
    In realtime a late or absent service sends nothing for some slots: a slot the plant has left
    behind by more than every delay is folded with what it has, and the run is complete once the
    plant, link and fusion have reported.
    """

    slots: int
    sizes: messages.Sizes
    n_y: list[int]  # per sensor
    delays: list[int]  # per sensor, in slots: slot t of sensor s is decoded iff t + delay < slots
    realtime: bool = False
    reporters: frozenset[str] = frozenset(REPORTERS)  # whose counters complete the run; + recorder if recorded
    services: frozenset[str] = frozenset()  # whose health reports complete the run (every one but the recorder)
    stats: dict[str, dict] = field(default_factory=dict)
    health: dict[str, dict] = field(default_factory=dict)  # by service: its longest freeze and its counters
    pending: dict[int, _Slot] = field(default_factory=dict)
    folded: int = 0  # slots 0..folded-1 are in the sums
    last_truth: int = -1  # the latest slot the plant has finished
    tx_seen: list[int] = field(init=False)  # per sensor: codewords seen (garbage is placed by arrival)
    cost: float = 0.0
    est: torch.Tensor = field(default_factory=lambda: torch.zeros(1, dtype=torch.float64))
    rec: torch.Tensor = field(init=False)  # (1, S)
    n_est: int = 0  # slots folded with an estimate: est and rec are means over those (all of them in lockstep)
    bits: np.ndarray = field(init=False)  # (S,) bits spent in the folded slots
    bits_ahead: dict[int, np.ndarray] = field(default_factory=dict)  # bits of slots not folded yet
    rx_counted: Once = field(init=False)  # the (sensor, origin slot) link messages whose bits are counted
    words: "hashlib._Hash" = field(default_factory=hashlib.sha256)  # every codeword sent, slot and sensor order

    def __post_init__(self) -> None:
        S = len(self.n_y)
        self.tx_seen = [0] * S
        self.rec = torch.zeros(1, S, dtype=torch.float64)
        self.bits = np.zeros(S)
        self.rx_counted = Once(S)

    @property
    def S(self) -> int:
        return len(self.n_y)

    def slot(self, t: int) -> _Slot | None:
        """Slot t's holder, or None for a slot that is outside the run or already folded."""
        if not self.folded <= t < self.slots:
            return None
        return self.pending.setdefault(t, _Slot())

    def _ready(self, t: int) -> bool:
        p = self.pending.get(t)
        S = self.S
        return (p is not None and p.truth is not None and p.x_hat is not None and p.u and len(p.obs) == S
                and len(p.tx) == S and len(p.rx) == S
                and all(s in p.decoded for s in range(S) if t + self.delays[s] < self.slots))

    def fold_ready(self) -> None:
        while self.folded < self.slots and (self._ready(self.folded) or self._left_behind(self.folded)):
            self._fold()

    def _left_behind(self, t: int) -> bool:
        """Realtime: the plant is well past slot t, whose other pieces may never come (a codeword late, a
        control missed). Not before its truth is in: a plant back from a stop publishes it again."""
        p = self.pending.get(t)
        return self.realtime and p is not None and p.truth is not None and self.last_truth > t + max(self.delays) + 2

    def missing(self) -> tuple[str, str]:
        """(the service a stalled run waits on: the first piece missing, in the order a slot's messages are made;
        what of its output is missing): for the link, which sensors' codewords of the slot it has not passed on (though the sensors' were seen), to tell a link stuck on one
        sensor's message from a link stuck as a whole."""
        for t in range(self.folded, self.slots):
            p = self.pending.get(t, _Slot())
            order = [("plant", len(p.obs) == self.S), ("rate_agent", p.grant),
                     *((f"sensor-{s}", s in p.tx) for s in range(self.S)), ("link", len(p.rx) == self.S),
                     ("fusion", p.x_hat is not None), ("controller", p.u), ("plant", p.truth is not None)]
            for who, there in order:
                if not there:
                    if who != "link":
                        return who, f"slot {t}"
                    held = [s for s in range(self.S) if s not in p.rx]
                    many = "s" * (len(held) > 1)
                    return who, f"slot {t}, the codeword{many} of sensor{many} {_span(held)}"
        return ", ".join(sorted(self.reporters - set(self.stats))), "its report"

    def _fold(self) -> None:
        """Add the oldest pending slot to the sums, as the simulator does; missing pieces count as nothing."""
        t = self.folded
        p = self.pending.pop(t, None) or _Slot()
        if p.truth is not None:  # the cost is the plant's, whether or not the fusion's estimate came
            self.cost += p.truth.cost
        if p.truth is not None and p.x_hat is not None:
            x, x_hat = torch.as_tensor(p.truth.x).unsqueeze(0), torch.as_tensor(p.x_hat).unsqueeze(0)
            y_hats, ys = [], []
            for s in range(self.S):
                d = p.decoded.get(s)  # never decoded (still in flight at the end): ŷ = 0
                sent = d is not None and d.sent
                y_hats.append(torch.as_tensor(d.y_hat if sent else np.zeros(self.n_y[s])).unsqueeze(0))
                ys.append(torch.as_tensor(p.obs.get(s, np.zeros(self.n_y[s]))).unsqueeze(0))
            e, r = slot_errors(x, x_hat, ys, y_hats)
            self.est, self.rec, self.n_est = self.est + e, self.rec + r, self.n_est + 1
        for s in range(self.S):
            self.words.update(p.tx.get(s, b""))
        if (ahead := self.bits_ahead.pop(t, None)) is not None:
            self.bits += ahead
        self.folded += 1

    def count_bits(self, cw: wire.Codeword, status: wire.RxStatus) -> None:
        """A codeword's link message, counted once (the link may send one again, to a reader that missed it),
        whenever it comes: before its slot folds or after (realtime folds a slot the plant has left behind
        with what it has)."""
        if not self.rx_counted.first(cw.sensor, cw.slot):
            return
        if status in SPENT:
            into = self.bits if cw.slot < self.folded else self.bits_ahead.setdefault(cw.slot, np.zeros(self.S))
            into[cw.sensor] += cw.bits

    def complete(self) -> bool:
        return ((self.realtime or self.folded == self.slots) and self.reporters <= set(self.stats)
                and self.services <= set(self.health))


def _ingest(c: Collected, key: str, data: bytes) -> None:
    """Take one message into `c` and fold what it completes; anything malformed, or for a slot outside the
    run, is ignored."""
    topic = key.split("/", 2)[2]
    kind = dataflow.message_type(topic)
    try:
        msg = kind.decode(data, c.sizes)
    except (wire.WireError, ValueError):
        if kind is messages.Sent:
            _take_codeword(c, topic, None)  # garbage sends no codeword, but takes its sensor's slot
            c.fold_ready()
        return  # the launcher only observes; the link counts malformed traffic
    take = _TAKE.get(kind)
    if take is not None:
        take(c, topic, msg)
    c.fold_ready()


def _take_truth(c: Collected, topic: str, msg: messages.Truth) -> None:
    if p := c.slot(msg.slot):
        p.truth = msg
        p.u = p.u or msg.control_missed  # the vehicle coasted: no control will count
        c.last_truth = max(c.last_truth, msg.slot)


def _take_grant(c: Collected, topic: str, msg: messages.Grant) -> None:
    if p := c.slot(msg.slot):
        p.grant = True


def _take_control(c: Collected, topic: str, msg: messages.Control) -> None:
    if topic == "controller/u" and (p := c.slot(msg.slot)):
        p.u = True


def _take_estimate(c: Collected, topic: str, msg: messages.Estimate) -> None:
    if p := c.slot(msg.slot):
        p.x_hat = msg.x_hat


def _take_observation(c: Collected, topic: str, msg: messages.Observation) -> None:
    s = msg.sensor
    if s < c.S and len(msg.y) == c.n_y[s] and (p := c.slot(msg.slot)):
        p.obs[s] = msg.y


def _take_codeword(c: Collected, topic: str, msg: messages.Sent | None) -> None:
    s = dataflow.sensor_of(topic)
    if s is None or s >= c.S:
        return
    cw = msg.codeword if msg is not None else None
    if cw is not None and cw.slot < c.tx_seen[s]:
        return  # a copy a sensor back from a stop published again
    # A sensor sends one message per slot, in order: place it by arrival (garbage names no slot),
    # but in realtime by its slot, as a sensor skips the slots it heard nothing for in time.
    slot = c.tx_seen[s]
    if c.realtime and cw is not None and slot <= cw.slot < c.slots:
        slot = cw.slot
    c.tx_seen[s] = slot + 1
    if p := c.slot(slot):
        p.tx[s] = cw.payload if cw is not None and cw.slot == slot else b""


def _take_rx(c: Collected, topic: str, msg: messages.Rx) -> None:
    cw, status = msg.codeword, msg.status
    if cw.sensor < c.S and 0 <= cw.slot < c.slots:  # NO_SLOT is outside the run
        c.count_bits(cw, status)
    if cw.sensor < c.S and (p := c.slot(cw.slot)):
        p.rx[cw.sensor] = (cw.bits, status)


def _take_decoded(c: Collected, topic: str, msg: messages.Decoded) -> None:
    if len(msg.y_hat) == c.n_y[msg.sensor] and (p := c.slot(msg.slot)):
        p.decoded[msg.sensor] = msg


def _take_json(c: Collected, topic: str, msg: messages.Json) -> None:
    tree, _, leaf = topic.rpartition("/")
    if leaf == "stats":
        c.stats[tree.split("/")[0]] = msg.body
    elif leaf == "health":
        c.health[dataflow.node_of(tree)] = msg.body


_TAKE = {messages.Truth: _take_truth, messages.Grant: _take_grant, messages.Control: _take_control,
         messages.Estimate: _take_estimate, messages.Observation: _take_observation, messages.Sent: _take_codeword,
         messages.Rx: _take_rx, messages.Decoded: _take_decoded, messages.Json: _take_json}


# Bits that count against the budget: what the shim let onto the link (a codeword the link then
# loses was still sent), as `bits` in the simulator.
SPENT = (wire.RxStatus.ADMITTED, wire.RxStatus.TRUNCATED, wire.RxStatus.LOST, wire.RxStatus.IN_FLIGHT)


def collector(scn: Scenario, slots: int, realtime: bool = False, recorded: bool = False) -> Collected:
    """The launcher's reduction of a run; a `recorded` run is complete only once the recorder has it all too."""
    return Collected(slots, messages.Sizes.of(scn), [sen.n_y for sen in scn.sensors],
                     [sen.link.delay for sen in scn.sensors], realtime,
                     frozenset(REPORTERS | {RECORDER} if recorded else REPORTERS), frozenset(dataflow.node_names(scn.S)))


def summarize(c: Collected, seed: int, slots: int | None = None) -> dict:
    """The metrics JSON of `scc-net sim` over the first `slots` slots (default all), computed with the
    simulator's own error functions; slots not complete yet are folded with what they have.

    `codewords_sha256` covers the codewords as the sensors sent them, in slot and sensor order.
    """
    T = c.slots if slots is None else slots
    c.fold_ready()
    while c.folded < T:
        c._fold()
    n = c.n_est or T
    ro = Rollout(cost=torch.tensor([c.cost / T], dtype=torch.float64), est=c.est / n, rec=c.rec / n,
                 bits=torch.as_tensor(c.bits / T).unsqueeze(0), codewords=None, traj=None)
    out = metrics(ro, seed, T)
    out["codewords_sha256"] = c.words.hexdigest()
    return out


async def _launch(spec: RunSpec, run_dir: Path, listen: list[str], progress: bool, live, keys: Path,
                  external: list[str], zenohd: Path | None = None) -> dict:
    """One run: the services checked, the router opened, the services started and in, the start command, the
    slots collected, every service stopped, the metrics."""
    scn = spec.scn()
    names, hosts = _services(spec, scn, external)
    node = _open(spec, security.issue(spec.run_id, names, keys), listen, zenohd)
    col = collector(scn, spec.slots, spec.mode == "realtime", spec.record is not None)
    inbox = node.inbox("**")
    procs: dict[str, Service] = {}
    try:
        logs = _start_services(spec, run_dir, hosts, keys, external, procs)
        watcher = asyncio.create_task(_watch(procs, logs))
        await _first(_ready(node, names), watcher)
        shutil.rmtree(keys)  # every session is open: the credentials need not outlive start-up on disk
        t0 = time.time() + START_MARGIN
        node.put("ctl", wire.encode_json(0, {"cmd": "start", "t0": t0}))
        end = t0 + (spec.slots + 2) * spec.period + REALTIME_GRACE  # realtime: every service is done by then
        await _first(_collect(spec, col, inbox, live, end, progress), watcher)
        watcher.cancel()
    finally:
        for t in asyncio.all_tasks() - {asyncio.current_task()}:
            t.cancel()  # the child watcher and any readiness wait, before the session goes
        node.put("ctl", wire.encode_json(0, {"cmd": "stop"}))
        _reap(procs)
        node.close()
    return _report(spec, col, t0)


def _services(spec: RunSpec, scn: Scenario, external: list[str]) -> tuple[list[str], dict[str, list[str]]]:
    """The run's services and the processes that host them, once the machine is known to hold them: before
    anything starts."""
    names = dataflow.node_names(scn.S, spec.record is not None)
    if unknown := sorted(set(external) - set(names)):
        raise ValueError(f"--external {', '.join(unknown)}: not a service of this run ({', '.join(names)})")
    if spec.sensors_per_process is None:
        spec.sensors_per_process = default_per_process(scn.S)
    procs = processes(names, spec.sensors_per_process, external)
    capacity.check(len(procs), len(set(names) - set(external)), f"{scn.name} ({scn.S} sensors)")
    return names, procs


def _open(spec: RunSpec, creds: security.Credentials, listen: list[str], zenohd: Path | None) -> Node:
    """The launcher's session: the run's router, or, with `zenohd`, a client of the user's router, which then
    enforces the run's rules from the configuration written for it."""
    lease = LEASE_MS[spec.mode]
    if zenohd is None:  # first: a port in use leaves no run folder
        return Node(spec.run_id, "launcher", creds, listen=listen, lease_ms=lease)
    router, client = security.hand_over(creds, Path(f"{zenohd}.users"))
    write_router_config(router, f"{ROOT}/{spec.run_id}", spec.connect, zenohd, lease_ms=lease)
    print(f"scc-net: start the run's router within {ROUTER_WAIT_S} s: zenohd -c {zenohd} "
          f"(it reads {zenohd}.users)", file=sys.stderr, flush=True)
    return Node(spec.run_id, "launcher", client, connect=spec.connect, connect_timeout_ms=ROUTER_WAIT_S * 1000,
                lease_ms=lease)


def _start_services(spec: RunSpec, run_dir: Path, hosts: dict[str, list[str]], keys: Path, external: list[str],
                    procs: dict[str, Service]) -> Path:
    """The run folder and spec, and every process the launcher starts, into `procs` as each starts (so that a
    failure part-way stops those already running); the external services' command lines printed. Returns the
    services' log folder."""
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    spec_path = run_dir / "spec.json"
    spec.save(spec_path)
    for name in external:  # started by the user, e.g. on another host (docs: several hosts)
        print(f"scc-net: start {name}: {shlex.join(command(spec_path, [name], keys))}", file=sys.stderr, flush=True)
    for name, hosted in hosts.items():
        procs[name] = Service(command(spec_path, hosted, keys), logs / f"{name}.log", {"PYTHONUNBUFFERED": "1"})
    return logs


async def _watch(procs: dict[str, Service], logs: Path) -> None:
    """Every service stays until stop: one that exits before, with any code (0 too), fails the run."""
    while True:
        for name, p in procs.items():
            if p.poll() is not None:
                tail = (logs / f"{name}.log").read_text().strip().splitlines()[-5:]
                raise RuntimeError(f"service {name} exited with code {p.returncode} before the end of "
                                   "the run:\n  " + "\n  ".join(tail))
        await asyncio.sleep(0.2)


async def _ready(node: Node, names: list[str]) -> None:
    await node.announce(names, timeout=READY_TIMEOUT)
    await node.wait_ready(names, timeout=READY_TIMEOUT)


async def _collect(spec: RunSpec, col: Collected, inbox, live, end: float, progress: bool) -> None:
    """Every message of the run into `col` (and the live view) until every slot is complete; realtime: until
    `end`, after which what is missing counts as silent; lockstep: a run with no news for STALL_TIMEOUT is
    stalled, and the error names what it waits on."""
    bar = tqdm(total=spec.slots, desc=f"run {spec.run_id}", unit="slot", file=sys.stderr, leave=False,
               disable=not progress)
    last = time.time()
    newest: dict[str, int] = {}
    try:
        while not col.complete():
            if col.realtime and time.time() > end:
                return  # what is missing is from a late or absent service: silent, as the shim counts it
            if not col.realtime and time.time() - last > STALL_TIMEOUT:
                who, what = col.missing()
                raise TimeoutError(f"run stalled at slot {col.folded} of {spec.slots}: no new message for "
                                   f"{STALL_TIMEOUT:.0f} s, waiting for {who} ({what})")
            try:
                key, data, _, _ = await asyncio.wait_for(inbox.get(), 1.0)
            except asyncio.TimeoutError:
                continue
            if _news(newest, key, data):  # a reader asking again, and the copies it gets, are no progress
                last = time.time()
            n = col.folded
            _ingest(col, key, data)
            if live is not None:
                live.on_message(key, data)
            bar.update(col.folded - n)
    finally:
        bar.close()


def _report(spec: RunSpec, col: Collected, t0: float) -> dict:
    """The run's metrics: the simulator's (`summarize`), then what only a run of processes has: who stayed
    silent or stalled, each service's counters, the slot rate and the slot-start jitter."""
    out = summarize(col, spec.seed)
    if silent := sorted((REPORTERS - set(col.stats)) | (col.services - set(col.health))):
        out["silent"] = silent  # realtime: still running at the end (hung); their counters are missing
    # Realtime only: there a stop costs deadlines; a lockstep run waits for whoever is slow, and loses nothing.
    if spec.mode == "realtime" and (stalls := stalled(col.health, spec.period)):
        out["stalls"] = stalls
    out["estimates_late"] = col.stats.get("fusion", {}).get("late_slots")
    out["controller_missed"] = col.health.get("controller", {}).get("missed")
    out["shim"] = col.stats.get("link", {}).get("sensors")
    if "downlink_bits" in col.stats.get("fusion", {}):
        out["downlink_bits_per_slot"] = col.stats["fusion"]["downlink_bits"] / spec.slots
    plant = col.stats.get("plant", {"control_misses": None, "loop_s": 0, "lateness_s": []})
    out["control_misses"] = plant["control_misses"]
    out["started_at"] = t0 - START_MARGIN  # epoch seconds of the start command, where start-up ends (bench/emulator.py)
    out["slots_per_s"] = spec.slots / plant["loop_s"] if plant["loop_s"] > 0 else None
    if plant["lateness_s"]:
        late = np.array(plant["lateness_s"]) * 1e3
        out["slot_start_jitter_ms"] = {"median": float(np.median(late)), "p99": float(np.percentile(late, 99)),
                                       "max": float(late.max())}
    return out


STALL_REPORT_S = 0.5  # an event loop that stood still longer than this (and two slots) was stopped or starved


def _news(newest: dict[str, int], key: str, data: bytes) -> bool:
    """Whether a message is for a slot later than any before it on its topic: the run moved on (a request to
    send again, and the copies sent, are not)."""
    if key.endswith("/resend"):
        return False
    try:
        slot = wire.parse_header(data)[1]
    except wire.WireError:
        return True  # garbage is still traffic of the run
    if slot <= newest.get(key, -1):
        return False
    newest[key] = slot
    return True


def stalled(health: dict[str, dict], period: float) -> dict[str, dict]:
    """The services whose event loop stood still for longer than STALL_REPORT_S and two slots: for how long,
    and from which slot on (realtime)."""
    limit = max(STALL_REPORT_S, 2 * period)
    return {name: {"seconds": h["frozen_s"], "from_slot": h.get("frozen_at_slot")}
            for name, h in sorted(health.items()) if h.get("frozen_s", 0.0) > limit}


async def _first(main, watcher: asyncio.Task):
    """Run `main` unless the child watcher raises first; on cancellation (Ctrl-C) cancel `main` too."""
    task = asyncio.ensure_future(main)
    try:
        done, _ = await asyncio.wait([task, watcher], return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not task.done():
            task.cancel()
    if watcher in done:
        watcher.result()
    return task.result()


def _reap(procs: dict[str, Service], grace: float = 3.0) -> None:
    """Wait for services to exit after stop; SIGTERM, then SIGKILL their process groups."""
    deadline = time.time() + grace
    for sig in (None, signal.SIGTERM, signal.SIGKILL):
        for p in procs.values():
            if p.poll() is None and sig is not None:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
        while time.time() < deadline and any(p.poll() is None for p in procs.values()):
            time.sleep(0.05)
        if all(p.poll() is not None for p in procs.values()):
            return
        deadline = time.time() + 3.0


def run(spec: RunSpec, out_dir: Path, listen: list[str] | None = None, progress: bool = True, live=None,
        external: list[str] | None = None, zenohd: Path | None = None) -> dict:
    """Run one emulation; returns the metrics dict (with `shim`, `run_id`, `run_dir`).

    `live`: a `scc_net.record.rerun_live.LiveView` that gets every message as it arrives (`scc-net run --rerun`).
    `external`: services the launcher does not start but waits for; it prints their command lines.
    The run's credentials live in a private temporary folder, removed once every service is in.
    `zenohd`: write the run's router configuration there (`transport.write_router_config`) for the user's
    `zenohd` on the `spec.connect` endpoints, and join that router instead of being the run's router."""
    run_dir = out_dir / spec.run_id
    if zenohd is not None and (listen or not spec.connect):
        raise ValueError("--zenohd: takes --connect ENDPOINT (where the router listens) and no --listen")
    listen = listen or [f"tcp/127.0.0.1:{free_port()}"]
    spec.connect = spec.connect or listen
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="scc-net-keys-", ignore_cleanup_errors=True) as keys:  # mode 0700
        out = asyncio.run(_launch(spec, run_dir, listen, progress, live, Path(keys), external or [], zenohd))
    out.update(run_id=spec.run_id, run_dir=str(run_dir), mode=spec.mode, wall_s=round(time.time() - t0, 3),
               recording=spec.record)
    return out
