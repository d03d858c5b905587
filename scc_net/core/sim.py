"""The batched, differentiable closed loop: `step(system, state, r, noise) -> (state, out)`.

B independent episodes advance together in float64 torch. One slot t:

  1. sensors observe   y_t^s = C^s x_t + w_t^s,  W_t^s = good·I or bad·I
  2. codecs            q = enc(y, diag W, r), (ŷ, Ŵ) = dec(q, diag W, r)
  3. fusion            x̂_t, Σ_t|t from the prior and every codeword that has arrived
                       (a link with a delay of d slots delivers slot t's codeword at t + d:
                       the filter re-runs the last D = max d slots, see `fuse_window`)
  4. controller        u_t = −K (x̂_t,ctl − x_des,t,ctl)   (ctl: the controlled objects' states)
  5. cost              J_t = e_tᵀ Q_c e_t + u_tᵀ R_c u_t   (e_t: TRUE deviation)
  6. plant             x_t+1 = F x_t + G u_t + H x_des,t + v_t
  7. fusion predicts   x̂_t+1|t, Σ_t+1|t;   virtual queue V_t+1 = V_t + Σ_s R_t^s − R

The pieces (`observe`, `fuse`, `lqr_control`, `plant_step`, `kf_predict`,
`queue_step`) are what the emulator's services call with B = 1; `step` is only
their composition. Gradients flow from J_t back through plant, controller, KF and
decoder into the encoder.
"""
from __future__ import annotations

import hashlib
import math
import sys
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from scc_net.core.codec import Codec
from scc_net.core.kalman import Decoded, kf_predict, kf_update
from scc_net.core.plant import Plant, lqr_control, mv, plant_step, stage_cost
from scc_net.core.policy import PolicyObs, RatePolicy
from scc_net.core.rng import Tapes, draw_tapes
from scc_net.core.scenario import Scenario

DTYPE = torch.float64


@dataclass
class System:
    """Everything fixed during a run: scenario, plant, one codec per sensor, budget."""

    scn: Scenario
    codecs: list[Codec]
    budget: float  # R, bits per slot over all sensors (for the virtual queue)
    control: bool = True  # False: the `no-control` scheme (u_ctl = 0)

    def __post_init__(self) -> None:
        self.plant: Plant = self.scn.plant()
        self.m = self.plant.t
        self.C = [torch.as_tensor(s.C, dtype=DTYPE) for s in self.scn.sensors]
        self.good, self.bad = self.scn.noise.good, self.scn.noise.bad
        self.delays = [s.link.delay for s in self.scn.sensors]
        self.D = max(self.delays)
        if self.scn.downlink:
            for s, c in enumerate(self.codecs):
                if c.downlink is None:
                    raise ValueError(f"sensor {s}: {type(c).__name__} cannot run with the scenario's downlink "
                                     "(dpcm codes against the fusion's prior; uc, none and pca are stateless)")


class SimState(NamedTuple):
    t: int
    x: torch.Tensor  # (B, n_x) true state
    x_des: torch.Tensor  # (B, n_x) the objects' references
    x_prior: torch.Tensor  # (B, n_x) prior of the oldest slot in the fusion window (x̂_t|t-1 when D = 0)
    P_prior: torch.Tensor  # (B, n_x, n_x)
    x_post: torch.Tensor  # (B, n_x) x̂_t-1 (last slot's estimate; x_0 at the start)
    P_post: torch.Tensor  # (B, n_x, n_x)
    V: torch.Tensor  # (B,) virtual queue
    enc: tuple  # per sensor
    dec: tuple  # per sensor
    window: tuple = ()  # the last D slots' `Pending` records (empty when no link has a delay)


class Pending(NamedTuple):
    """One slot of the fusion window: what was decoded for it, and how the filter moved on."""

    meas: list[Decoded]  # per sensor
    sent: list[torch.Tensor]  # per sensor (B,) bool: a usable codeword for this slot exists
    x_des: torch.Tensor
    u: torch.Tensor | None = None  # the control applied after this slot (None for the current one)


class SlotNoise(NamedTuple):
    v: torch.Tensor  # (B, n_x) process noise
    n: list[torch.Tensor]  # per sensor (B, n_y) standard normal
    bad: torch.Tensor  # (B, S) bool
    lost: torch.Tensor  # (B, S) bool: the link loses this slot's codeword (and acknowledges the loss)
    in_flight: torch.Tensor | None = None  # (B, S) bool: the codeword would arrive after the episode


class SlotOut(NamedTuple):
    cost: torch.Tensor  # (B,)
    est_err: torch.Tensor  # (B,) ‖x − x̂‖² / n_x
    rec_err: torch.Tensor  # (B, S) ‖y − ŷ‖² / n_y (ŷ = 0 for a sensor that sent nothing)
    bits: torch.Tensor  # (B, S) payload bits
    sent: torch.Tensor  # (B, S) bool
    q: list[torch.Tensor]  # per sensor (B, n_z) codeword indices
    x: torch.Tensor  # (B, n_x) true state at t
    x_hat: torch.Tensor  # (B, n_x)
    x_des: torch.Tensor
    u: torch.Tensor  # (B, n_u)
    y: list[torch.Tensor]
    y_hat: list[torch.Tensor]


def reset(sys_: System, x0: torch.Tensor) -> SimState:
    B = x0.shape[0]
    n = sys_.plant.n_x
    P0 = sys_.scn.sigma0 * torch.eye(n, dtype=DTYPE).expand(B, n, n).clone()
    enc, dec = zip(*(c.init_state(x0) for c in sys_.codecs))
    return SimState(0, x0, sys_.plant.x_des0(x0), x0.clone(), P0, x0.clone(), P0.clone(), x0.new_zeros(B), enc, dec)


def noise_variance(sys_: System, bad: torch.Tensor) -> torch.Tensor:
    """(B, S) scalar W_t^s from the noise state."""
    return torch.where(bad, torch.as_tensor(sys_.bad, dtype=DTYPE), torch.as_tensor(sys_.good, dtype=DTYPE))


def observe(sys_: System, x: torch.Tensor, noise: SlotNoise) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Each sensor's raw observation y^s and diag W^s, both (B, n_y)."""
    var = noise_variance(sys_, noise.bad)
    ys, ws = [], []
    for s, (C, n) in enumerate(zip(sys_.C, noise.n)):
        w = var[:, s : s + 1].expand(-1, C.shape[0])
        ys.append(mv(C, x) + torch.sqrt(w) * n)
        ws.append(w)
    return ys, ws


def fuse_window(sys_: System, x_prior, P_prior, window: tuple, current: Pending):
    """x̂_t, Σ_t|t and the posterior of the window's oldest slot.

    Slot k's codeword from sensor s counts once it has arrived, i.e. t − k >= d_s.
    With no delays the window is empty and this is one Kalman update.
    """
    slots = (*window, current)
    x, P = x_prior, P_prior
    oldest = None
    for i, rec in enumerate(slots):
        age = len(slots) - 1 - i
        avail = [m if age >= d else torch.zeros_like(m) for m, d in zip(rec.sent, sys_.delays)]
        x, P = kf_update(x, P, sys_.C, rec.meas, avail)
        if sys_.scn.zoom > 1.0:
            P = zoom_out(P, rec.meas, avail, sys_.scn.zoom)
        if i == 0:
            oldest = (x, P)
        if rec.u is not None:
            x, P = kf_predict(x, P, rec.u, rec.x_des, sys_.m)
    return x, P, oldest


def zoom_out(P: torch.Tensor, meas: list[Decoded], avail: list[torch.Tensor], zoom: float) -> torch.Tensor:
    """Σ_t|t × zoom in the rows where a codeword that counted came from an overloaded quantizer: the error
    there may be far larger than the filter's Gaussian model of the quantizer says. With the downlink every
    encoder codes against this prior, so its cells widen by √zoom at once (a "zooming" quantizer)."""
    hit = [d.overload & m for d, m in zip(meas, avail) if d.overload is not None]
    if not hit:
        return P
    over = torch.stack(hit, -1).any(-1)
    return torch.where(over[:, None, None], zoom * P, P)


def advance_window(sys_: System, x_prior, P_prior, window: tuple, current: Pending, oldest_post):
    """(prior of the new oldest slot, window) after slot t's control u_t is known."""
    window = (*window, current)
    if len(window) <= sys_.D:
        return x_prior, P_prior, window
    x_p, P_p = kf_predict(*oldest_post, window[0].u, window[0].x_des, sys_.m)
    return x_p, P_p, window[1:]


def downlink_bits(bits: torch.Tensor, sent: torch.Tensor) -> torch.Tensor:
    """(B,) bits of a slot's downlink: per sensor its noise state and whether its codeword counted, the payloads
    that counted, and u_t as two float64. The sensors already hear the grant. (The wire message is longer.)"""
    return 2 * bits.shape[-1] + (bits * sent).sum(-1) + 128


def queue_step(V: torch.Tensor, bits: torch.Tensor, budget: float) -> torch.Tensor:
    """V_t+1 = V_t + Σ_s R_t^s − R."""
    return V + bits.sum(-1).to(V.dtype) - budget


def control_law(sys_: System, x_hat: torch.Tensor, x_des: torch.Tensor) -> torch.Tensor:
    u = lqr_control(x_hat, x_des, sys_.m)
    return u if sys_.control else torch.zeros_like(u)


def slot_errors(x, x_hat, ys, y_hats) -> tuple[torch.Tensor, torch.Tensor]:
    """(‖x − x̂‖²/n_x (B,), ‖y − ŷ‖²/n_y (B, S)); ŷ must already be 0 where nothing was sent."""
    rec = torch.stack([((y - yh) ** 2).mean(-1) for y, yh in zip(ys, y_hats)], -1)
    return ((x - x_hat) ** 2).mean(-1), rec


def step(sys_: System, st: SimState, r: torch.Tensor, noise: SlotNoise) -> tuple[SimState, SlotOut]:
    """Advance every episode one slot under rate allocation r (B, S)."""
    ys, ws = observe(sys_, st.x, noise)
    enc, dec, meas, sent, qs, bits = [], [], [], [], [], []
    for s, codec in enumerate(sys_.codecs):
        r_s = r[:, s]
        st_enc, st_dec = st.enc[s], st.dec[s]
        if sys_.scn.downlink and codec.downlink == "prior":  # both ends code against the fusion's prior
            st_enc, st_dec = codec.prior_state(st.x_prior, st.P_prior, st.x_des)
        q, e = codec.encode(ys[s], ws[s], r_s, st_enc)
        lost = noise.lost[:, s]
        if lost.any():  # the link's acknowledgement: the encoder moves on as its decoder does, from r = 0
            e = codec.encode(ys[s], ws[s], torch.where(lost, torch.zeros_like(r_s), r_s), st_enc)[1]
        if noise.in_flight is not None:  # admitted (and acknowledged so), but arriving after the episode
            lost = lost | noise.in_flight[:, s]
        r_rx = torch.where(lost, torch.zeros_like(r_s), r_s)  # what the decoder gets
        d, dd = codec.decode(q, ws[s], r_rx, st_dec)
        enc.append(e), dec.append(dd), meas.append(d), qs.append(q)
        sent.append(codec.sent(r_s) & ~lost)
        bits.append(codec.bits(r_s))
    x_hat, P, oldest = fuse_window(sys_, st.x_prior, st.P_prior, st.window, Pending(meas, sent, st.x_des))
    u = control_law(sys_, x_hat, st.x_des)
    cost = stage_cost(st.x, st.x_des, u, sys_.m)
    x_next, x_des_next = plant_step(st.x, st.x_des, u, noise.v, sys_.m)
    x_prior, P_prior, window = advance_window(sys_, st.x_prior, st.P_prior, st.window,
                                              Pending(meas, sent, st.x_des, u), oldest)
    bits_t = torch.stack(bits, -1)
    y_hat = [torch.where(m.unsqueeze(-1), d.y_hat, torch.zeros_like(d.y_hat)) for d, m in zip(meas, sent)]
    est, rec = slot_errors(st.x, x_hat, ys, y_hat)
    out = SlotOut(
        cost=cost, est_err=est, rec_err=rec, bits=bits_t, sent=torch.stack(sent, -1),
        q=qs, x=st.x, x_hat=x_hat, x_des=st.x_des, u=u, y=ys, y_hat=y_hat,
    )
    nxt = SimState(st.t + 1, x_next, x_des_next, x_prior, P_prior, x_hat, P, queue_step(st.V, bits_t, sys_.budget),
                   tuple(enc), tuple(dec), window)
    return nxt, out


def slot_noise(tapes: Tapes, t: int, in_flight: np.ndarray | None = None) -> SlotNoise:
    """Slot t's randomness; `in_flight` (S,) bool marks links whose codeword would arrive after the episode."""
    return SlotNoise(
        v=torch.as_tensor(tapes.v[:, t]),
        n=[torch.as_tensor(n[:, t]) for n in tapes.n],
        bad=torch.as_tensor(tapes.bad[:, t]),
        lost=torch.as_tensor(tapes.lost[:, t]),
        in_flight=None if in_flight is None else torch.as_tensor(in_flight).expand(tapes.lost.shape[0], -1),
    )


def observation(st: SimState, bad: torch.Tensor) -> PolicyObs:
    return PolicyObs(st.t, bad, st.V, st.x_post, st.P_post, st.x_des)


TRAJ_KEYS = ("x", "x_hat", "x_des", "u", "bits", "V", "bad", "cost", "y", "y_hat")


@dataclass
class Rollout:
    """Per-episode sums and (optionally) the stacked trajectory of a run."""

    cost: torch.Tensor  # (E,) mean over slots
    est: torch.Tensor  # (E,)
    rec: torch.Tensor  # (E, S)
    bits: torch.Tensor  # (E, S) mean bits per slot
    codewords: list[bytes] | None  # per episode, every codeword in slot, sensor order
    traj: dict[str, np.ndarray] | None
    downlink: torch.Tensor | None = None  # (E,) mean downlink bits per slot (scenario downlink)


def rollout(
    sys_: System,
    policy: RatePolicy,
    tapes: Tapes,
    slots: int,
    *,
    hash_codewords: bool = True,
    record: bool = False,
    progress: bool = False,
    grad: bool = False,
) -> Rollout:
    """Run all episodes in `tapes` for `slots` slots (one batch)."""
    E = tapes.episodes
    x0 = torch.as_tensor(tapes.x0, dtype=DTYPE)
    with torch.set_grad_enabled(grad):
        st = reset(sys_, x0)
        pst = policy.init_state(E)
        cost = x0.new_zeros(E)
        est = x0.new_zeros(E)
        rec = x0.new_zeros(E, sys_.scn.S)
        bits = x0.new_zeros(E, sys_.scn.S)
        down = x0.new_zeros(E)
        per_slot: list[np.ndarray] = []  # (E,) object arrays: slot t's codewords of each episode, sensors joined
        traj: dict[str, list] = {k: [] for k in TRAJ_KEYS} if record else {}
        it = range(slots)
        if progress:
            it = tqdm(it, desc=f"sim {sys_.scn.name}", unit="slot", file=sys.stderr, leave=False)
        delays = np.array(sys_.delays)
        for t in it:
            # A codeword that would arrive after the episode's end never reaches fusion: it counts as
            # sent (bits spent) and lost (ŷ = 0 in rec_mse), exactly as the emulator sees it.
            noise = slot_noise(tapes, t, in_flight=t + delays >= slots)
            r, pst = policy.act(observation(st, noise.bad), pst)
            V_t = st.V
            st, out = step(sys_, st, r, noise)
            cost = cost + out.cost
            est = est + out.est_err
            rec = rec + out.rec_err
            bits = bits + out.bits.to(DTYPE)
            down = down + downlink_bits(out.bits, out.sent).to(DTYPE)
            if hash_codewords:
                rn = r.numpy()
                joined = np.full(E, b"", dtype=object)
                for s, (c, q) in enumerate(zip(sys_.codecs, out.q)):
                    joined = joined + np.array(c.pack(q.detach().numpy(), rn[:, s]), dtype=object)
                per_slot.append(joined)
            if record:
                for k, v in (("x", out.x), ("x_hat", out.x_hat), ("x_des", out.x_des), ("u", out.u),
                             ("bits", out.bits), ("V", V_t), ("bad", noise.bad), ("cost", out.cost),
                             ("y", torch.cat(out.y, -1)), ("y_hat", torch.cat(out.y_hat, -1))):
                    traj[k].append(v.detach().numpy().copy())
    return Rollout(
        cost=cost / slots, est=est / slots, rec=rec / slots, bits=bits / slots,
        codewords=[b"".join(col[e] for col in per_slot) for e in range(E)] if hash_codewords else None,
        traj={k: np.stack(v, 1) for k, v in traj.items()} if record else None,
        downlink=down / slots if sys_.scn.downlink else None,
    )


def evaluate(sys_: System, policy: RatePolicy, episodes: int, seed: int, slots: int | None = None, *,
             record: bool = False) -> Rollout:
    """The one evaluation harness (training's held-out checks, `reproduce`, PPO): episodes 0..E−1 of `seed`'s
    tapes, so every scheme and policy meets the same noise and costs can be paired; no gradient."""
    slots = slots or sys_.scn.slots
    return rollout(sys_, policy, draw_tapes(sys_.scn, seed, episodes, slots), slots, hash_codewords=False,
                   record=record)


def sha256_codewords(words: list[bytes]) -> str:
    h = hashlib.sha256()
    for w in words:
        h.update(w)
    return h.hexdigest()


def metrics(ro: Rollout, seed: int, slots: int) -> dict[str, Any]:
    """The metrics JSON shared by `scc-net sim` and `scc-net run`."""
    E = ro.cost.shape[0]
    cost = ro.cost.detach().numpy()
    out: dict[str, Any] = {
        "lqr_cost": float(cost.mean()),
        "lqr_cost_sem": float(cost.std(ddof=1) / math.sqrt(E)) if E > 1 else None,
        "est_mse": float(ro.est.mean()),
        "rec_mse": float(ro.rec.mean()),
        "bits_per_slot": float(ro.bits.sum(-1).mean()),
        "bits_per_sensor": [float(b) for b in ro.bits.mean(0)],
        "codewords_sha256": sha256_codewords(ro.codewords) if ro.codewords is not None else None,
        "episodes": E,
        "slots": slots,
        "seed": seed,
    }
    if ro.downlink is not None:
        out["downlink_bits_per_slot"] = float(ro.downlink.mean())
    return out
