"""Replay, verify and inspect MCAP recordings (`scc-net replay`, `scc-net replay --verify`, `scc-net info`).

- `replay` republishes recorded wire bytes onto Zenoh with the recorded timing
  (rosbag-style), acting as the run's launcher, so a new fusion or controller
  (`python -m services.fusion --spec SPEC --credentials KEYS/fusion.json --standalone
  --connect EP`) can run against recorded sensor traffic. As the launcher it is the
  router: it issues the replayed run's credentials (`scc_net.emulator.security`) into a folder
  (`--credentials DIR`, or a temporary one, named on stderr) or reuses those there,
  and after its last message routes on until the services have gone quiet.
- `verify` re-runs the shim's admission on the recorded codewords and grants, and re-decodes what it
  admitted through the run's codecs, Kalman filter and controller, offline. What is discrete or copied
  (codewords, acknowledgements, counters, which sensors counted) must match the record exactly; the
  recomputed floats (ŷ, x̂, Σ, u) within `RTOL` of their scale, or bit for bit with `exact`.
- `info` summarizes a recording: scenario, duration, channels, bits, metrics.

`verify` and `info` take a `recording.Stream` (one slot in memory at a time) or a whole `Recording`.
"""
from __future__ import annotations

import asyncio
import math
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from scc_net.emulator import security
from scc_net.emulator import dataflow, wire
from scc_net.emulator.messages import Decoded, Sizes
from scc_net.emulator.launcher import _ingest, collector, summarize
from scc_net.emulator.fusion import FusionCentre, received
from scc_net.core.plant import mv
from scc_net.record.recording import Recording, Stream
from scc_net.core.rng import initial_state, link_losses
from scc_net.emulator.service import RunSpec
from scc_net.emulator.shim import COUNTED, ON_LINK, Once, admit, lose
from scc_net.core.kalman import kf_predict_mean
from scc_net.core.sim import System, control_law
from scc_net.emulator.transport import Node


Source = Recording | Stream  # iterates Records; `truncated`, `damaged`, `complete_slots` once read through


def _spec(rec: Source) -> RunSpec:
    return RunSpec(**rec.spec)


# Slots a slot's message may arrive late at the recorder (seen: 2 in lockstep on 2 cores); in realtime, also
# the seconds after which a service back from a stop has published again what its lapsed session lost.
VERIFY_LAG = 64
REPUBLISHED_WITHIN_S = 10.0
QUIET_S = 2.0  # replay routes on after its last message until the run has been this quiet: services caught up
# Recomputed floats agree within |Δ| <= RTOL (1 + |x|) across BLAS kernels: docs/verify.md derives it from the
# filter's conditioning (python bench/verify_tolerance.py prints the terms), and says why it still catches damage.
RTOL = 1e-9


class _Checks:
    """Mismatches (the first few named) and the largest float differences: exact or within RTOL."""

    def __init__(self, exact: bool, rtol: float = RTOL):
        self.exact, self.rtol = exact, rtol
        self.first: list[str] = []
        self.n = 0
        self.max_abs = self.max_rel = 0.0

    def fail(self, what: str) -> None:
        self.n += 1
        if len(self.first) < 5:
            self.first.append(what)

    def same(self, what: str, got, want) -> None:
        """Discrete or copied things: equal, always."""
        if got != want:
            self.fail(f"{what}: {got!r} in the recomputation, {want!r} in the record")

    def close(self, what: str, got: np.ndarray, want: np.ndarray | None) -> None:
        """Floats recomputed through linear algebra: equal bit for bit under `exact`, else within the tolerance."""
        if want is None or got.shape != want.shape:
            self.fail(f"{what}: {'missing' if want is None else f'shape {want.shape}, recomputed {got.shape}'}")
            return
        got, want = np.asarray(got, float), np.asarray(want, float)
        same_nan = np.array_equal(np.isnan(got), np.isnan(want))
        diff = np.where(np.isnan(got) | np.isnan(want), 0.0, np.abs(got - want))
        rel = diff / (1.0 + np.abs(np.nan_to_num(want)))
        if diff.size:
            self.max_abs, self.max_rel = max(self.max_abs, float(diff.max())), max(self.max_rel, float(rel.max()))
        ok = np.array_equal(got, want, equal_nan=True) if self.exact else same_nan and bool((rel <= self.rtol).all())
        if not ok:
            self.fail(f"{what}: off by {float(rel.max()) if rel.size else 0:.3g} of 1 + |x|")


class _Shim:
    """Re-runs the shim's admission on the recorded codewords and grants, exactly: what reached fusion, its
    acknowledgement, and (at the end) the shim's counters."""

    def __init__(self, spec: RunSpec, scn, codecs, checks: _Checks):
        self.spec, self.codecs, self.checks = spec, codecs, checks
        self.lost = link_losses(scn, spec.seed, 0, spec.slots)
        self.grants: dict[int, np.ndarray] = {}
        self.no_grant: set[int] = set()  # slots the shim had no grant for in time (realtime): it took r = 0
        self.tx: dict[tuple[int, int], bytes] = {}
        self.acks: dict[tuple[int, int], int] = {}
        self.count = [dict.fromkeys(("admitted_bits", *COUNTED.values()), 0) for _ in codecs]
        self.tallied = Once(len(codecs))  # the link messages counted (a copy sent again is not)

    def take(self, topic: str, slot: int, raw: bytes) -> None:
        if topic == "rate/grant":
            self.grants[slot] = wire.decode_grant(raw, len(self.codecs))[1]
        elif topic == "link/inputs" and not wire.decode_json(raw)[1].get("grant", True):
            self.no_grant.add(slot)
        elif topic.startswith("sensor/") and topic.endswith("/tx"):
            self.tx[(slot, int(topic.split("/")[1]))] = raw
        elif topic.startswith("link/ack/"):
            _, s, rate = wire.decode_ack(raw)
            self.acks[(slot, s)] = rate

    def tally(self, raw: bytes) -> None:
        """Every link/rx of the run, in flight at its end included, into the recount of the shim's counters."""
        cw, status, _ = wire.decode_rx(raw)
        if cw.slot == wire.NO_SLOT or not self.tallied.first(cw.sensor, cw.slot):
            return
        if status == wire.RxStatus.IN_FLIGHT:
            status = wire.RxStatus.LOST if self.lost[cw.slot, cw.sensor] else wire.RxStatus.ADMITTED
        c = self.count[cw.sensor]
        if status in (*ON_LINK, wire.RxStatus.LOST):
            c["admitted_bits"] += cw.bits
        if key := COUNTED.get(status):
            c[key] += 1

    def check(self, s: int, cw: wire.Codeword, status: wire.RxStatus) -> None:
        """One codeword that reached fusion (origin slot cw.slot) against the shim's rule on what was sent."""
        k, codec = cw.slot, self.codecs[s]
        if status in (wire.RxStatus.DEADLINE, wire.RxStatus.IN_FLIGHT):  # timing: not in the record to re-judge
            return
        sent_r, data = self.grants.get(k), self.tx.pop((k, s), None)
        r = np.zeros(len(self.codecs), dtype=np.int64) if k in self.no_grant else sent_r
        if r is None or data is None:
            self.checks.fail(f"slot {k}: no {'rate/grant' if r is None else f'sensor/{s}/tx'} in the record")
            return
        granted = int(codec.bits(torch.tensor([int(r[s])]))[0])
        if sent_r is not None and not self.spec.faults.get(str(s)):  # the sensor codes under the grant it got
            declared = int(codec.bits(torch.tensor([int(sent_r[s])]))[0])
            if (sent := wire.decode_codeword(data)).bits != declared:
                self.checks.same(f"slot {k}: bits sensor {s} declared under its grant", declared, sent.bits)
        truncate = self.spec.over_budget == "truncate" and codec.prefix_decodable
        want_cw, want_status, _ = admit(data, s, k, granted, truncate)
        want_cw, want_status = lose(want_cw, want_status, self.lost[k, s])
        self.checks.same(f"slot {k}: link/rx/{s}", (cw, status), (want_cw, want_status))
        ack = received(codec, cw, status, int(r[s]))[0] or 0
        self.checks.same(f"slot {k}: link/ack/{s}", ack, self.acks.pop((k, s), None))

    def forget(self, before: int) -> None:
        self.no_grant = {k for k in self.no_grant if k >= before}
        for d in (self.grants, self.tx, self.acks):
            for key in [key for key in d if (key if isinstance(key, int) else key[0]) < before]:
                del d[key]

    def check_counters(self, stats: list[dict]) -> None:
        for s, (want, got) in enumerate(zip(stats, self.count)):
            for key, n in got.items():
                self.checks.same(f"link/stats: sensor {s} {key}", n, want.get(key))


def verify(rec: Source, exact: bool = False, rtol: float = RTOL) -> dict:
    """Re-run the shim's admission, fusion and controller on the recorded traffic; compare with the record.

    What is discrete or copied (codewords as admitted, acknowledgements, the shim's counters, which sensors
    counted) must match exactly; what is recomputed through floating-point linear algebra (ŷ, x̂, Σ, u)
    within |Δ| <= rtol (1 + |x|), or bit for bit with `exact` (the same machine). Reads once, front to back:
    slot t is checked as soon as all its messages are in (or VERIFY_LAG slots later, missing what is
    missing), so only the slots in flight are held. Damage before the end of the file fails; a clean cut of
    its tail checks the complete slots before it.
    """
    v = _Verifier(rec, _Checks(exact, rtol))
    for r in rec:
        v.take(r)
    v.finish()
    checks = v.checks
    return {"ok": not checks.n and v.checked > 0 and not rec.damaged, "slots_checked": v.checked,
            "mismatches": checks.n, "first_mismatches": checks.first,
            "max_abs_diff": checks.max_abs, "max_rel_diff": checks.max_rel,
            "tolerance": "exact" if exact else f"|Δ| <= {rtol:g} (1 + |x|)",
            "damaged": rec.truncated if rec.damaged else None,
            "truncated": None if rec.damaged else rec.truncated}


class _Verifier:
    """`verify`'s replica of the run: the shim, the fusion centre and the controller, fed the record slot by slot."""

    def __init__(self, rec: Source, checks: _Checks):
        self.rec, self.checks = rec, checks
        self.spec = spec = _spec(rec)
        self.scn = scn = spec.scn()
        x0 = torch.as_tensor(initial_state(scn, spec.seed, 0)).unsqueeze(0)
        self.fc = FusionCentre(scn, spec.scheme, x0, spec.models)
        self.ctl = System(scn, codecs=[], budget=0.0, control=spec.scheme != "no-control")
        self.shim = _Shim(spec, scn, self.fc.sys.codecs, checks)
        self.held: dict[int, dict[str, bytes]] = {}  # slot -> topic (link/rx/<s> by delivery slot) -> wire bytes
        self.decoded: dict[tuple[int, int], Decoded] = {}  # (origin slot, sensor) -> what the fusion published
        self.link_stats = None
        self.checked, self.newest = 0, -1
        self.x_des = scn.plant().x_des0(x0)
        self.x_des_prev = self.x_des.clone()
        self.ctl_x, self.ctl_u = x0.clone(), None  # what the controller controlled the last slot on, and with
        self.applied = int(rec.metadata["run"].get("format", 1)) >= 2  # the plant says what it applied
        self.base = {"plant/noise", "fusion/estimate", *(f"link/rx/{s}" for s in range(scn.S)),
                     *(("plant/applied", "plant/truth") if self.applied else ("rate/grant", "controller/u"))}
        self.topics = {*self.base, "rate/grant", "controller/u", "controller/inputs", "fusion/inputs", "plant/truth"}
        self.sizes = Sizes.of(scn)
        self.realtime = spec.mode == "realtime"
        self.lag = VERIFY_LAG + (math.ceil(REPUBLISHED_WITHIN_S / spec.period) if self.realtime else 0)

    def take(self, r) -> None:
        """One record message; then every slot that is ready (or VERIFY_LAG behind the newest) is checked."""
        slot = r.body.get("slot", -1)
        if r.topic.startswith("link/rx/"):
            self.shim.tally(r.raw)
        elif r.topic == "link/stats":
            self.link_stats = r.body.get("body", {}).get("sensors")
        if not self.checked <= slot < self.spec.slots:
            return
        if r.topic == "fusion/decoded":
            self.decoded[(slot, r.body["sensor"])] = Decoded.decode(r.raw, self.sizes)
        elif r.topic in ("rate/grant", "link/inputs") or r.topic.startswith(("sensor/", "link/ack/")):
            self.shim.take(r.topic, slot, r.raw)
        if r.topic in self.topics:
            self.held.setdefault(slot, {})[r.topic] = r.raw
            self.newest = max(self.newest, slot)
        # A slot's messages come from several publishers, in any order, but fusion's ŷ before its estimate.
        # In realtime a slot waits the whole lag: a service back from a stop publishes again what its lapsed
        # session lost, so a slot's `controller/inputs` (the controller predicted) can come after its control.
        held = self.held
        while self.checked in held and ((not self.realtime and self.ready(held[self.checked]))
                                        or self.newest - self.checked > self.lag):
            self.check_slot(self.checked, held.pop(self.checked))
            self.checked += 1

    def finish(self) -> None:
        """The last slots, as far as the file is complete, and the shim's counters if they cover the whole run."""
        while self.checked < self.rec.complete_slots:
            self.check_slot(self.checked, self.held.pop(self.checked, {}))
            self.checked += 1
        if self.link_stats is not None and not self.rec.truncated:
            self.shim.check_counters(self.link_stats)

    def dec(self, by: dict[str, bytes], topic: str):
        """The typed message of `topic` in a slot's record."""
        return dataflow.message_type(topic).decode(by[topic], self.sizes)

    def coasted(self, by: dict[str, bytes]) -> bool:
        return self.applied and self.dec(by, "plant/truth").control_missed

    def no_grant(self, by: dict[str, bytes]) -> bool:
        return "fusion/inputs" in by and not self.dec(by, "fusion/inputs").body.get("grant", True)

    def ready(self, by: dict[str, bytes]) -> bool:
        """All of a slot's messages are in: a grant unless the fusion went without, and the control. A slot the
        plant coasted waits for it too: the controller may still send it late, and what it did then (used an
        estimate or predicted) is the next slots' starting point; one that never comes is checked VERIFY_LAG
        slots on."""
        return self.base <= by.keys() and ("rate/grant" in by or self.no_grant(by)) and "controller/u" in by

    def check_slot(self, t: int, by: dict[str, bytes]) -> None:
        if missing := sorted(k for k in self.base if k not in by):
            self.checks.fail(f"slot {t}: no {', '.join(missing)} in the record")
            return
        if "rate/grant" in by:
            r = self.dec(by, "rate/grant").r
        elif self.no_grant(by):  # the fusion waited for it to the end of the next slot, then took r = 0
            r = np.zeros(self.scn.S, dtype=np.int64)
        else:
            self.checks.fail(f"slot {t}: no rate/grant in the record")
            return
        x_hat = self._fuse(t, by, r)
        self.fc.end(self._control(t, by, x_hat))
        self.x_des_prev, self.x_des = self.x_des, mv(self.ctl.m["A"], self.x_des)
        self.shim.forget(t - self.fc.sys.D - 1)

    def _fuse(self, t: int, by: dict[str, bytes], r: np.ndarray) -> np.ndarray:
        """The slot's deliveries through the shim's check and the fusion; its decodes and estimate compared."""
        fc, checks = self.fc, self.checks
        fc.begin(t, self.dec(by, "plant/noise").bad, r)
        for s in range(self.scn.S):
            rx = self.dec(by, f"link/rx/{s}")
            cw, status = rx.codeword, rx.status
            if cw.slot != wire.NO_SLOT:
                self.shim.check(s, cw, status)
            got = fc.receive(s, cw, status)
            if got is not None:
                k, ok, y_hat = got
                want = self.decoded.pop((k, s), None)
                checks.same(f"slot {k}: sensor {s} decoded", (s, ok), None if want is None else (want.sensor, want.sent))
                checks.close(f"slot {k}: ŷ of sensor {s}", y_hat, None if want is None else want.y_hat)
        x_hat, P, flags = fc.estimate()
        est = self.dec(by, "fusion/estimate")
        checks.close(f"slot {t}: x̂", x_hat, est.x_hat)
        checks.close(f"slot {t}: Σ", P.reshape(-1), est.Sigma.reshape(-1))
        checks.same(f"slot {t}: sensors counted", flags.tolist(), est.counted.tolist())
        return x_hat

    def _control(self, t: int, by: dict[str, bytes], x_hat: np.ndarray):
        """The controller's control on what it had (the estimate, or its prediction when none came in time),
        compared; returns the control the plant applied."""
        checks = self.checks
        if "controller/inputs" in by:  # no estimate in time: the controller predicted from what it had
            self.ctl_x = kf_predict_mean(self.ctl_x, self.ctl_u, self.x_des_prev, self.ctl.m)
        else:
            self.ctl_x = torch.as_tensor(x_hat).unsqueeze(0)
        u_ctl = None
        if "controller/u" in by:
            u_ctl = self.dec(by, "controller/u").u
            checks.close(f"slot {t}: u", control_law(self.ctl, self.ctl_x, self.x_des)[0].numpy(), u_ctl)
            self.ctl_u = torch.as_tensor(u_ctl).unsqueeze(0)
        elif not self.coasted(by):
            checks.fail(f"slot {t}: no controller/u in the record, and the plant did not coast")
        if not self.applied:
            return u_ctl
        u_act = self.dec(by, "plant/applied").u  # the control as sent, or nothing where it missed the slot: exact
        want = np.zeros(self.fc.n_u) if self.coasted(by) else u_ctl
        checks.same(f"slot {t}: control the plant applied", u_act.tolist(), want.tolist())
        return u_act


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
        "machine": rec.metadata.get("machine", {}),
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
    names = dataflow.node_names(_spec(rec).scn().S, record=True)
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
