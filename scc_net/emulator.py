"""The launcher behind `scc-net run`: spawns every service as a process, runs, collects, shuts down.

It listens on a loopback endpoint that every service connects to, waits until
all services are ready (`scc_net.transport`), sends start, watches the truth,
estimate, observation and codeword streams to compute the same metrics as
`scc-net sim`, then sends stop and reaps every process (also on Ctrl-C or when a
service dies). Logs: <out>/<run-id>/logs/<service>.log, each line with the run id.
"""
from __future__ import annotations

import asyncio
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import wire
from .scenario import Scenario
from .service import RunSpec, service_names
from .sim import Rollout, metrics, slot_errors
from .transport import Node

READY_TIMEOUT = 120.0  # 9 Python processes importing torch on 2 cores take a while
START_MARGIN = 0.5  # seconds between start and slot 0, so realtime slot 0 is not a cold start


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_run_id(scheme: str, seed: int) -> str:
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{scheme}-s{seed}-{secrets.token_hex(2)}"


def commands(spec_path: Path, n_sensors: int, record: bool) -> dict[str, list[str]]:
    py = [sys.executable, "-m"]
    cmds = {"plant": py + ["services.plant"], "link": py + ["services.link"], "fusion": py + ["services.fusion"],
            "controller": py + ["services.controller"], "rate_agent": py + ["services.rate_agent"]}
    for s in range(n_sensors):
        cmds[f"sensor-{s}"] = py + ["services.sensor", "--sensor", str(s)]
    if record:
        cmds["recorder"] = py + ["services.recorder"]
    return {k: v + ["--spec", str(spec_path)] for k, v in cmds.items()}


@dataclass
class Collected:
    """What the launcher hears, by slot."""

    slots: int
    S: int
    truth: dict[int, np.ndarray] = field(default_factory=dict)
    estimate: dict[int, np.ndarray] = field(default_factory=dict)
    obs: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    tx: dict[tuple[int, int], bytes] = field(default_factory=dict)
    rx: dict[tuple[int, int], tuple[int, wire.RxStatus]] = field(default_factory=dict)  # by origin slot: bits, status
    decoded: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # by origin slot: [s, sent, ŷ...]
    expected_decoded: int = 0
    stats: dict[str, dict] = field(default_factory=dict)

    def complete(self) -> bool:
        n = self.slots
        return (len(self.truth) == n and len(self.estimate) == n and len(self.obs) == n * self.S
                and len(self.tx) == n * self.S and len(self.rx) == n * self.S
                and len(self.decoded) == self.expected_decoded
                and {"link", "plant", "fusion"} <= set(self.stats))


def _ingest(c: Collected, key: str, data: bytes) -> None:
    topic = key.split("/", 2)[2]
    try:
        if topic == "plant/truth":
            slot, v = wire.decode_floats(data, wire.T.TRUTH)
            c.truth[slot] = v
        elif topic == "fusion/estimate":
            slot, v = wire.decode_floats(data, wire.T.ESTIMATE)
            c.estimate[slot] = v
        elif topic.startswith("plant/obs/"):
            slot, s, _, y = wire.decode_obs(data)
            c.obs[(slot, s)] = y
        elif topic.startswith("sensor/") and topic.endswith("/tx"):
            s = int(topic.split("/")[1])
            try:
                slot = wire.decode_codeword(data).slot
            except wire.WireError:
                slot = len([k for k in c.tx if k[1] == s])  # garbage: count it in arrival order
            c.tx[(slot, s)] = data
        elif topic.startswith("link/rx/"):
            cw, status, _ = wire.decode_rx(data)
            if cw.slot != wire.NO_SLOT:
                c.rx[(cw.slot, cw.sensor)] = (cw.bits, status)
        elif topic == "fusion/decoded":
            slot, v = wire.decode_floats(data, wire.T.DECODED)
            c.decoded[(slot, int(v[0]))] = v[1:]
        elif topic.endswith("/stats"):
            c.stats[topic.split("/")[0]] = wire.decode_json(data)[1]
    except (wire.WireError, ValueError):
        pass  # the launcher only observes; the link counts malformed traffic


# Bits that count against the budget: what the shim let onto the link (a codeword the link then
# loses was still sent), as `bits` in the simulator.
SPENT = (wire.RxStatus.ADMITTED, wire.RxStatus.TRUNCATED, wire.RxStatus.LOST, wire.RxStatus.IN_FLIGHT)


def summarize(c: Collected, scn: Scenario, seed: int) -> dict:
    """The metrics JSON of `scc-net sim`, computed with the simulator's own error functions.

    `codewords_sha256` covers the codewords as the sensors sent them, in slot and sensor order.
    """
    T, S = c.slots, c.S
    cost = torch.zeros(1, dtype=torch.float64)
    est = torch.zeros(1, dtype=torch.float64)
    rec = torch.zeros(1, S, dtype=torch.float64)
    bits = torch.zeros(1, S, dtype=torch.float64)
    words = bytearray()
    n_y = [sen.n_y for sen in scn.sensors]
    for t in range(T):
        tr, es = c.truth[t], c.estimate[t]
        x, x_hat = torch.as_tensor(tr[:8]).unsqueeze(0), torch.as_tensor(es[:8]).unsqueeze(0)
        y_hats = []
        for s in range(S):
            d = c.decoded.get((t, s))  # never decoded (still in flight at the end): ŷ = 0
            sent = d is not None and d[0] > 0
            y_hats.append(torch.as_tensor(d[1:] if sent else np.zeros(n_y[s])).unsqueeze(0))
        ys = [torch.as_tensor(c.obs[(t, s)]).unsqueeze(0) for s in range(S)]
        e, r = slot_errors(x, x_hat, ys, y_hats)
        cost = cost + float(tr[18])
        est, rec = est + e, rec + r
        for s in range(S):
            try:
                words += wire.decode_codeword(c.tx.get((t, s), b"")).payload
            except wire.WireError:
                pass
            n_bits, status = c.rx.get((t, s), (0, wire.RxStatus.EMPTY))  # absent: a cut recording
            if status in SPENT:
                bits[0, s] += n_bits
    ro = Rollout(cost=cost / T, est=est / T, rec=rec / T, bits=bits / T, codewords=[words], traj=None)
    return metrics(ro, seed, T)


async def _launch(spec: RunSpec, spec_path: Path, log_dir: Path, listen: list[str], progress: bool, live=None) -> dict:
    scn = spec.scn()
    names = service_names(scn.S, spec.record is not None)
    node = Node(spec.run_id, "launcher", listen=listen, connect=[])
    col = Collected(spec.slots, scn.S)
    col.expected_decoded = sum(max(0, spec.slots - sen.link.delay) for sen in scn.sensors)
    inbox = node.inbox("**")
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    try:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        for name, cmd in commands(spec_path, scn.S, spec.record is not None).items():
            f = open(log_dir / f"{name}.log", "w")
            logs.append(f)
            procs[name] = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)

        async def watch_children() -> None:
            while True:
                for name, p in procs.items():
                    if p.poll() is not None and p.returncode != 0:
                        tail = (log_dir / f"{name}.log").read_text().strip().splitlines()[-5:]
                        raise RuntimeError(f"service {name} exited with code {p.returncode}:\n  " + "\n  ".join(tail))
                await asyncio.sleep(0.2)

        watcher = asyncio.create_task(watch_children())

        async def ready() -> None:
            await node.announce(names, timeout=READY_TIMEOUT)
            await node.wait_ready(names, timeout=READY_TIMEOUT)

        await _first(ready(), watcher)
        node.put("ctl", wire.encode_json(0, {"cmd": "start", "t0": time.time() + START_MARGIN}))
        bar = tqdm(total=spec.slots, desc=f"run {spec.run_id}", unit="slot", file=sys.stderr, leave=False,
                   disable=not progress)

        async def collect() -> None:
            last = time.time()
            while not col.complete():
                try:
                    key, data, _, _ = await asyncio.wait_for(inbox.get(), 1.0)
                except asyncio.TimeoutError:
                    if time.time() - last > 60:
                        missing = spec.slots - len(col.truth)
                        raise TimeoutError(f"run stalled: {missing} slots without a plant update for 60 s") from None
                    continue
                last = time.time()
                n = len(col.truth)
                _ingest(col, key, data)
                if live is not None:
                    live.on_message(key, data)
                bar.update(len(col.truth) - n)

        await _first(collect(), watcher)
        bar.close()
        watcher.cancel()
    finally:
        for t in asyncio.all_tasks() - {asyncio.current_task()}:
            t.cancel()  # the child watcher and any readiness wait, before the session goes
        node.put("ctl", wire.encode_json(0, {"cmd": "stop"}))
        _reap(procs)
        node.close()
        for f in logs:
            f.close()
    out = summarize(col, scn, spec.seed)
    out["shim"] = col.stats["link"]["sensors"]
    plant = col.stats["plant"]
    out["control_misses"] = plant["control_misses"]
    out["slots_per_s"] = spec.slots / plant["loop_s"] if plant["loop_s"] > 0 else None
    if plant["lateness_s"]:
        late = np.array(plant["lateness_s"]) * 1e3
        out["slot_start_jitter_ms"] = {"median": float(np.median(late)), "p99": float(np.percentile(late, 99)),
                                       "max": float(late.max())}
    return out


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


def _reap(procs: dict[str, subprocess.Popen], grace: float = 3.0) -> None:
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


def run(spec: RunSpec, out_dir: Path, listen: list[str] | None = None, progress: bool = True, live=None) -> dict:
    """Run one emulation; returns the metrics dict (with `shim`, `run_id`, `run_dir`).

    `live`: a `scc_net.viewer.LiveView` that gets every message as it arrives (`scc-net run --rerun`)."""
    run_dir = out_dir / spec.run_id
    log_dir = run_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    listen = listen or [f"tcp/127.0.0.1:{free_port()}"]
    spec.connect = spec.connect or listen
    spec_path = run_dir / "spec.json"
    spec.save(spec_path)
    t0 = time.time()
    out = asyncio.run(_launch(spec, spec_path, log_dir, listen, progress, live))
    out.update(run_id=spec.run_id, run_dir=str(run_dir), mode=spec.mode, wall_s=round(time.time() - t0, 3),
               recording=spec.record)
    return out
