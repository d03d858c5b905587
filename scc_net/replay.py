"""Replay, verify and inspect MCAP recordings (`scc-net replay`, `scc-net replay --verify`, `scc-net info`).

- `replay` republishes recorded wire bytes onto Zenoh with the recorded timing
  (rosbag-style), acting as the run's launcher, so a new fusion or controller
  (`python -m services.fusion --spec SPEC --standalone --connect EP`) can run
  against recorded sensor traffic.
- `verify` re-decodes the recorded admitted codewords through the run's codecs,
  Kalman filter and controller, offline, and checks every decoded ŷ, estimate,
  covariance and control against the record, bit for bit.
- `info` summarizes a recording: scenario, duration, channels, bits, metrics.
"""
from __future__ import annotations

import asyncio
import time
from collections import Counter

import numpy as np
import torch

from . import wire
from .emulator import Collected, _ingest, summarize
from .fusion import FusionCentre
from .plant import mv
from .recording import Recording
from .rng import initial_state
from .service import RunSpec
from .sim import System, control_law
from .transport import Node


def _spec(rec: Recording) -> RunSpec:
    return RunSpec(**rec.spec)


def verify(rec: Recording) -> dict:
    """Re-run fusion and controller on the recorded link traffic; compare with the record."""
    spec = _spec(rec)
    scn = spec.scn()
    T, S = rec.complete_slots, scn.S
    x0 = torch.as_tensor(initial_state(scn, spec.seed, 0)).unsqueeze(0)
    fc = FusionCentre(scn, spec.scheme, x0, spec.models)
    ctl = System(scn, codecs=[], budget=0.0, control=spec.scheme != "no-control")
    by: dict[tuple[str, int], bytes] = {}
    rx: dict[tuple[int, int], bytes] = {}
    decoded: dict[tuple[int, int], np.ndarray] = {}
    for r in rec.records:
        slot = r.body.get("slot", -1)
        if r.topic.startswith("link/rx/"):
            rx[(slot, r.body["sensor"])] = r.raw
        elif r.topic == "fusion/decoded":
            decoded[(slot, r.body["sensor"])] = wire.decode_floats(r.raw, wire.T.DECODED)[1]
        else:
            by[(r.topic, slot)] = r.raw
    mismatches: list[str] = []

    def check(what: str, got: np.ndarray, want: np.ndarray | None) -> None:
        if want is None or got.shape != want.shape or not np.array_equal(got, want):
            mismatches.append(what)

    x_des = x0.clone()
    for t in range(T):
        fc.begin(t, wire.decode_flags(by[("plant/noise", t)], wire.T.NOISE)[1],
                 wire.decode_grant(by[("rate/grant", t)], S)[1])
        for s in range(S):
            if (t, s) not in rx:
                mismatches.append(f"slot {t}: no link/rx/{s} in the record")
                continue
            cw, status, _ = wire.decode_rx(rx[(t, s)])
            got = fc.receive(s, cw, status)
            if got is not None:
                k, ok, y_hat = got
                check(f"slot {k}: ŷ of sensor {s}", np.array([s, float(ok), *y_hat]), decoded.get((k, s)))
        x_hat, P, flags = fc.estimate()
        est = wire.decode_floats(by[("fusion/estimate", t)], wire.T.ESTIMATE)[1]
        check(f"slot {t}: x̂", x_hat, est[:8])
        check(f"slot {t}: Σ", P.reshape(-1), est[8:72])
        u_rec = wire.decode_floats(by[("controller/u", t)], wire.T.CONTROL, 2)[1]
        u = control_law(ctl, torch.as_tensor(x_hat).unsqueeze(0), x_des)[0].numpy()
        check(f"slot {t}: u", u, u_rec)
        fc.end(u_rec)
        x_des = mv(ctl.m["A"], x_des)
    return {"ok": not mismatches and T > 0, "slots_checked": T, "mismatches": len(mismatches),
            "first_mismatches": mismatches[:5], "truncated": rec.truncated}


def info(rec: Recording) -> dict:
    spec = _spec(rec)
    scn = spec.scn()
    counts = Counter(r.topic for r in rec.records)
    times = [r.log_time for r in rec.records]
    col = Collected(rec.complete_slots, scn.S)
    for r in rec.records:
        _ingest(col, f"scc/{spec.run_id}/{r.topic}", r.raw)
    out = {
        "run_id": spec.run_id, "scenario": scn.name, "scheme": spec.scheme, "policy": spec.policy,
        "rate": spec.rate, "budget": spec.budget, "seed": spec.seed, "mode": spec.mode,
        "slots_planned": spec.slots, "slots_complete": rec.complete_slots,
        "duration_s": (max(times) - min(times)) / 1e9 if times else 0.0,
        "messages": len(rec.records), "channels": dict(sorted(counts.items())),
        "truncated": rec.truncated, "versions": rec.metadata.get("versions", {}),
    }
    if rec.complete_slots:
        m = summarize(col, scn, spec.seed)
        out["metrics"] = {k: m[k] for k in ("lqr_cost", "est_mse", "rec_mse", "bits_per_slot", "bits_per_sensor",
                                            "codewords_sha256")}
    stats = next((r.body.get("body") for r in rec.topic("link/stats")), None)
    if stats:
        out["shim"] = stats["sensors"]
    return out


async def _replay(rec: Recording, speed: float, topics: list[str] | None, loop: bool, run_id: str,
                  listen: list[str], connect: list[str], wait_for: list[str]) -> int:
    node = Node(run_id, "launcher", listen=listen, connect=connect)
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
                return sent
    finally:
        node.close()


def replay(rec: Recording, speed: float = 1.0, topics: list[str] | None = None, loop: bool = False,
           run_id: str | None = None, listen: list[str] | None = None, connect: list[str] | None = None,
           wait_for: list[str] | None = None) -> int:
    """Publish the recording; returns the number of messages sent."""
    return asyncio.run(_replay(rec, speed, topics, loop, run_id or rec.spec["run_id"],
                               listen or ["tcp/127.0.0.1:7447"], connect or [], wait_for or []))
