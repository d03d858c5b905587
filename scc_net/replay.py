"""Replay, verify and inspect MCAP recordings (`scc-net replay`, `scc-net replay --verify`, `scc-net info`).

- `replay` republishes recorded wire bytes onto Zenoh with the recorded timing
  (rosbag-style), acting as the run's launcher, so a new fusion or controller
  (`python -m services.fusion --spec SPEC --credentials KEYS/fusion.json --standalone
  --connect EP`) can run against recorded sensor traffic. As the launcher it is the
  router: it issues the replayed run's credentials (`scc_net.security`) into a folder
  (`--credentials DIR`, or a temporary one, named on stderr) or reuses those there,
  and after its last message routes on until the services have gone quiet.
- `verify` re-decodes the recorded admitted codewords through the run's codecs,
  Kalman filter and controller, offline, and checks every decoded ŷ, estimate,
  covariance and control against the record, bit for bit.
- `info` summarizes a recording: scenario, duration, channels, bits, metrics.

`verify` and `info` take a `recording.Stream` (one slot in memory at a time) or a whole `Recording`.
"""
from __future__ import annotations

import asyncio
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from . import security, wire
from .emulator import _ingest, collector, summarize
from .fusion import FusionCentre
from .plant import mv
from .recording import Recording, Stream
from .rng import initial_state
from .service import RunSpec, service_names
from .sim import System, control_law
from .transport import Node


Source = Recording | Stream  # iterates Records; `truncated`, `damaged`, `complete_slots` once read through


def _spec(rec: Source) -> RunSpec:
    return RunSpec(**rec.spec)


_PER_SLOT = ("plant/noise", "rate/grant", "fusion/estimate", "controller/u")
VERIFY_LAG = 64  # slots a slot's message may arrive late at the recorder (seen: 2 in lockstep on 2 cores)
QUIET_S = 2.0  # replay routes on after its last message until the run has been this quiet: services caught up


def verify(rec: Source) -> dict:
    """Re-run fusion and controller on the recorded link traffic; compare with the record.

    Reads once, front to back: slot t is checked as soon as all its messages are in (or VERIFY_LAG
    slots later, missing what is missing), so only the slots in flight are held. Damage before the end
    of the file fails; a clean cut of its tail checks the complete slots before it.
    """
    spec = _spec(rec)
    scn = spec.scn()
    S = scn.S
    x0 = torch.as_tensor(initial_state(scn, spec.seed, 0)).unsqueeze(0)
    fc = FusionCentre(scn, spec.scheme, x0, spec.models)
    ctl = System(scn, codecs=[], budget=0.0, control=spec.scheme != "no-control")
    held: dict[int, dict[str, bytes]] = {}  # slot -> topic (link/rx/<s> by delivery slot) -> wire bytes
    decoded: dict[tuple[int, int], np.ndarray] = {}  # (origin slot, sensor) -> [s, sent, ŷ...]
    mismatches: list[str] = []  # the first few
    n_mismatches = checked = 0
    x_des = x0.clone()

    def mismatch(what: str) -> None:
        nonlocal n_mismatches
        n_mismatches += 1
        if len(mismatches) < 5:
            mismatches.append(what)

    max_diff = 0.0  # the largest |recomputed − recorded| among same-shaped values: last-bit drift or real damage

    def check(what: str, got: np.ndarray, want: np.ndarray | None) -> None:
        nonlocal max_diff
        if want is None or got.shape != want.shape or not np.array_equal(got, want):
            mismatch(what)
            if want is not None and got.shape == want.shape:
                max_diff = max(max_diff, float(np.nanmax(np.abs(np.asarray(got, float) - np.asarray(want, float)))))

    def check_slot(t: int, by: dict[str, bytes]) -> None:
        nonlocal x_des
        missing = [k for k in _PER_SLOT if k not in by]
        if missing:
            mismatch(f"slot {t}: no {', '.join(missing)} in the record")
            return
        fc.begin(t, wire.decode_flags(by["plant/noise"], wire.T.NOISE)[1], wire.decode_grant(by["rate/grant"], S)[1])
        for s in range(S):
            if f"link/rx/{s}" not in by:
                mismatch(f"slot {t}: no link/rx/{s} in the record")
                continue
            cw, status, _ = wire.decode_rx(by[f"link/rx/{s}"])
            got = fc.receive(s, cw, status)
            if got is not None:
                k, ok, y_hat = got
                check(f"slot {k}: ŷ of sensor {s}", np.array([s, float(ok), *y_hat]), decoded.pop((k, s), None))
        x_hat, P, flags = fc.estimate()
        est = wire.decode_floats(by["fusion/estimate"], wire.T.ESTIMATE)[1]
        check(f"slot {t}: x̂", x_hat, est[:8])
        check(f"slot {t}: Σ", P.reshape(-1), est[8:72])
        u_rec = wire.decode_floats(by["controller/u"], wire.T.CONTROL, 2)[1]
        u = control_law(ctl, torch.as_tensor(x_hat).unsqueeze(0), x_des)[0].numpy()
        check(f"slot {t}: u", u, u_rec)
        fc.end(u_rec)
        x_des = mv(ctl.m["A"], x_des)

    needed = {*_PER_SLOT, *(f"link/rx/{s}" for s in range(S))}
    newest = -1
    for r in rec:
        slot = r.body.get("slot", -1)
        if not checked <= slot < spec.slots:
            continue
        if r.topic == "fusion/decoded":
            decoded[(slot, r.body["sensor"])] = wire.decode_floats(r.raw, wire.T.DECODED)[1]
        elif r.topic in needed:
            held.setdefault(slot, {})[r.topic] = r.raw
            newest = max(newest, slot)
        # A slot's messages come from several publishers, in any order, but fusion's ŷ before its estimate.
        while checked in held and (needed <= held[checked].keys() or newest - checked > VERIFY_LAG):
            check_slot(checked, held.pop(checked))
            checked += 1
    while checked < rec.complete_slots:  # the last slots, as far as the file is complete
        check_slot(checked, held.pop(checked, {}))
        checked += 1
    return {"ok": not n_mismatches and checked > 0 and not rec.damaged, "slots_checked": checked,
            "mismatches": n_mismatches, "first_mismatches": mismatches, "max_abs_diff": max_diff,
            "damaged": rec.truncated if rec.damaged else None,
            "truncated": None if rec.damaged else rec.truncated}


def info(rec: Source) -> dict:
    """Scenario, duration, channels, bits and metrics of a recording, read once with the launcher's collector."""
    spec = _spec(rec)
    scn = spec.scn()
    counts: Counter[str] = Counter()
    t_min, t_max = None, None
    col = collector(scn, spec.slots, spec.mode == "realtime")  # a realtime sensor skips slots it heard late
    stats = None
    for r in rec:
        counts[r.topic] += 1
        t_min = r.log_time if t_min is None else min(t_min, r.log_time)
        t_max = r.log_time if t_max is None else max(t_max, r.log_time)
        _ingest(col, f"scc/{spec.run_id}/{r.topic}", r.raw)
        if r.topic == "link/stats" and stats is None:
            stats = r.body.get("body")
    out = {
        "run_id": spec.run_id, "scenario": scn.name, "scheme": spec.scheme, "policy": spec.policy,
        "rate": spec.rate, "budget": spec.budget, "seed": spec.seed, "mode": spec.mode,
        "slots_planned": spec.slots, "slots_complete": rec.complete_slots,
        "duration_s": (t_max - t_min) / 1e9 if counts else 0.0,
        "messages": sum(counts.values()), "channels": dict(sorted(counts.items())),
        "damaged": rec.truncated if rec.damaged else None, "truncated": None if rec.damaged else rec.truncated,
        "versions": rec.metadata.get("versions", {}),
    }
    if rec.complete_slots:
        m = summarize(col, spec.seed, rec.complete_slots)
        out["metrics"] = {k: m[k] for k in ("lqr_cost", "est_mse", "rec_mse", "bits_per_slot", "bits_per_sensor",
                                            "codewords_sha256")}
    if stats:
        out["shim"] = stats["sensors"]
    return out


async def _replay(rec: Recording, speed: float, topics: list[str] | None, loop: bool, run_id: str,
                  listen: list[str], connect: list[str], wait_for: list[str], keys: Path, say_keys: bool) -> int:
    names = service_names(_spec(rec).scn().S, record=True)
    if (keys / f"{security.LAUNCHER}.json").exists():
        creds = security.load_launcher(keys, run_id, names)
    else:
        creds = security.issue(run_id, names, keys)
    node = Node(run_id, "launcher", creds, listen=listen, connect=connect)
    if say_keys:  # once the endpoint is open: a port in use stays a one-line error
        print(f"scc-net: credentials for --standalone services: {keys}/<service>.json", file=sys.stderr, flush=True)
    traffic = node.inbox("**")  # what the services send: as their router, replay stays until they are done
    try:
        await node.announce([], timeout=1.0)
        if wait_for:
            await node.wait_ready(wait_for, timeout=120.0)
        msgs = sorted((r for r in rec.records if not topics or r.topic.startswith(tuple(topics)) or r.topic == "ctl"),
                      key=lambda r: r.log_time)
        sent = 0
        while True:
            t0, base = time.time(), msgs[0].log_time if msgs else 0
            for r in msgs:
                if speed > 0:
                    await asyncio.sleep(max(0.0, t0 + (r.log_time - base) / 1e9 / speed - time.time()))
                data = r.raw
                if r.topic == "ctl":  # start with a fresh clock; never stop the listeners' services
                    if r.body.get("body", {}).get("cmd") != "start":
                        continue
                    data = wire.encode_json(0, {**r.body["body"], "t0": time.time() + 0.5})
                node.put(r.topic, data)
                sent += 1
            if not loop:
                while True:
                    try:
                        await asyncio.wait_for(traffic.get(), QUIET_S)
                    except asyncio.TimeoutError:
                        return sent
    finally:
        node.close()


def replay(rec: Recording, speed: float = 1.0, topics: list[str] | None = None, loop: bool = False,
           run_id: str | None = None, listen: list[str] | None = None, connect: list[str] | None = None,
           wait_for: list[str] | None = None, credentials: Path | None = None) -> int:
    """Publish the recording; returns the number of messages sent.

    `credentials`: the folder of the services' credentials for the run, filled if it has none; by default a
    temporary one, removed at the end."""
    args = (rec, speed, topics, loop, run_id or rec.spec["run_id"], listen or ["tcp/127.0.0.1:7447"], connect or [],
            wait_for or [])
    if credentials is not None:
        return asyncio.run(_replay(*args, credentials, say_keys=False))
    with tempfile.TemporaryDirectory(prefix="scc-net-keys-") as keys:
        return asyncio.run(_replay(*args, Path(keys), say_keys=True))
