"""Codec training losses at the paper's three semantic levels, on batches of episodes.

- L1 (offline): reconstruction, mean ‖y − ŷ‖²/N_y over uncompressed trajectories.
- L2 (offline): estimation, one Kalman update per slot from the uncompressed run's
  own x̂_t-1, Σ_t-1|t-1 (the paper's auxiliary inputs) with the decoder's ŷ and Ŵ,
  mean ‖x − x̂‖²/8.
- L3 (online): the LQR cost of closed-loop rollouts through encoder, quantizer,
  decoder, Kalman filter, LQR and plant, backpropagated through time.
Bits per element are drawn from 1..6 for each episode of a batch, so one codec
serves every rate.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .codecs import Codec, Uncompressed
from .kalman import kf_predict, kf_update
from .policies import RatePolicy
from .rng import draw_tapes
from .scenario import MAX_BITS, Scenario
from .sim import System, noise_variance, observation, reset, slot_noise, step

LEVELS = ("L1", "L2", "L3")


def single_sensor(scn: Scenario, s: int) -> Scenario:
    """The scenario with sensor s alone (codecs are trained one sensor at a time, as in the paper)."""
    noise = scn.noise
    if noise.model == "schedule":
        noise = dataclasses.replace(noise, segments=tuple((n, (bad[s],)) for n, bad in noise.segments))
    return dataclasses.replace(scn, sensors=(scn.sensors[s],), noise=noise)


@dataclasses.dataclass
class Trajectories:
    """Uncompressed closed-loop data for one sensor: (E, T, ...) float64 tensors."""

    y: torch.Tensor
    w: torch.Tensor
    x: torch.Tensor
    x_post: torch.Tensor  # x̂_t-1 of the uc filter (x_0 at t = 0)
    P_post: torch.Tensor
    x_des: torch.Tensor
    u_prev: torch.Tensor  # u_t-1 (0 at t = 0)
    x_des_prev: torch.Tensor


def collect(scn: Scenario, seed: int, episodes: int, slots: int) -> Trajectories:
    """Run the (single-sensor) scenario uncompressed and keep what L1/L2 training needs."""
    sys_ = System(scn, [Uncompressed(s.n_y) for s in scn.sensors], budget=0.0)
    tapes = draw_tapes(scn, seed, episodes, slots)
    st = reset(sys_, torch.as_tensor(tapes.x0))
    keep: dict[str, list] = {k: [] for k in ("y", "w", "x", "x_post", "P_post", "x_des", "u_prev", "x_des_prev")}
    u_prev, x_des_prev = torch.zeros(episodes, 2, dtype=torch.float64), st.x_des.clone()
    r = torch.zeros(episodes, scn.S, dtype=torch.int64)
    with torch.no_grad():
        for t in range(slots):
            noise = slot_noise(tapes, t)
            nxt, out = step(sys_, st, r, noise)
            var = noise_variance(sys_, noise.bad)[:, :1].expand(-1, out.y[0].shape[1])
            for k, v in (("y", out.y[0]), ("w", var), ("x", st.x), ("x_post", st.x_post), ("P_post", st.P_post),
                         ("x_des", st.x_des), ("u_prev", u_prev), ("x_des_prev", x_des_prev)):
                keep[k].append(v.clone())
            u_prev, x_des_prev, st = out.u, st.x_des, nxt
    return Trajectories(**{k: torch.stack(v, 1) for k, v in keep.items()})


def random_rates(episodes: int, gen: torch.Generator) -> torch.Tensor:
    """r in 1..6 per episode."""
    return torch.randint(1, MAX_BITS + 1, (episodes,), generator=gen)


def _codec_pass(codec: Codec, data: Trajectories, r: torch.Tensor):
    E, T, _ = data.y.shape
    enc, dec = codec.init_state(data.x[:, 0])
    for t in range(T):
        q, enc = codec.encode(data.y[:, t], data.w[:, t], r, enc)
        d, dec = codec.decode(q, data.w[:, t], r, dec)
        yield t, d


def l1_loss(codec: Codec, data: Trajectories, r: torch.Tensor) -> torch.Tensor:
    errs = [((data.y[:, t] - d.y_hat) ** 2).mean(-1) for t, d in _codec_pass(codec, data, r)]
    return torch.stack(errs, 1).mean()


def l2_loss(codec: Codec, scn: Scenario, data: Trajectories, r: torch.Tensor) -> torch.Tensor:
    m, C = scn.plant().t, torch.as_tensor(scn.sensors[0].C)
    errs = []
    for t, d in _codec_pass(codec, data, r):
        if t == 0:
            x_p, P_p = data.x_post[:, 0], data.P_post[:, 0]
        else:
            x_p, P_p = kf_predict(data.x_post[:, t], data.P_post[:, t], data.u_prev[:, t], data.x_des_prev[:, t], m)
        x_hat, _ = kf_update(x_p, P_p, [C], [d], [torch.ones_like(r, dtype=torch.bool)])
        errs.append(((data.x[:, t] - x_hat) ** 2).mean(-1))
    return torch.stack(errs, 1).mean()


class PerEpisodeRate(RatePolicy):
    """Each episode keeps its own r (one sensor)."""

    def __init__(self, r: torch.Tensor):
        self.r = r

    def act(self, obs, state):
        return self.r.unsqueeze(-1), state


def l3_loss(codec: Codec, scn: Scenario, seed: int, episodes: int, slots: int, r: torch.Tensor) -> torch.Tensor:
    """Mean LQR cost of closed-loop rollouts with the codec in the loop (BPTT through everything)."""
    sys_ = System(scn, [codec], budget=0.0)
    tapes = draw_tapes(scn, seed, episodes, slots)
    pol = PerEpisodeRate(r)
    st = reset(sys_, torch.as_tensor(tapes.x0))
    cost = torch.zeros(episodes, dtype=torch.float64)
    for t in range(slots):
        noise = slot_noise(tapes, t)
        rr, _ = pol.act(observation(st, noise.bad), None)
        st, out = step(sys_, st, rr, noise)
        cost = cost + out.cost
    return (cost / slots).mean()


def y_scale(data: Trajectories) -> float:
    return float(np.sqrt(float(data.y.var())))
