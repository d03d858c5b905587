"""Codec training losses at the paper's three semantic levels, on batches of episodes.

Offline, as the paper prescribes (the default for its `gru`/`ae` codecs at L1 and L2):
- L1: reconstruction, mean ‖y − ŷ‖²/N_y over uncompressed trajectories.
- L2: estimation, one Kalman update per slot from the uncompressed run's
  own x̂_t-1, Σ_t-1|t-1 (the paper's auxiliary inputs) with the decoder's ŷ and Ŵ,
  mean ‖x − x̂‖²/8.
Closed loop (always at L3; the default for the Kalman-aided `kgru`/`kae` at every level):
rollouts through encoder, quantizer, decoder, Kalman filter, LQR and plant, so the codec
trains on the trajectories it produces itself, backpropagated through time; the per-slot
loss is the level's: ‖y − ŷ‖²/N_y with the ŷ the fusion's decoder gives (L1), the fusion's
‖x − x̂‖²/8 (L2), or the LQR stage cost (L3).
Bits per element are drawn from 1..6 for each episode of a batch, so one codec
serves every rate.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from scc_net.codecs.linear import Uncompressed
from scc_net.core.codec import Codec
from scc_net.core.kalman import kf_predict, kf_update
from scc_net.core.policy import Fixed, RatePolicy
from scc_net.core.rng import Tapes, draw_tapes
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.core.seeds import CODEC_HELDOUT_SEED
from scc_net.core.sim import System, evaluate, noise_variance, observation, reset, slot_noise, step
from scc_net.rate.policies import diffuse


def single_sensor(scn: Scenario, s: int) -> Scenario:
    """The scenario with sensor s alone (codecs are trained one sensor at a time, as in the paper)."""
    noise = scn.noise
    if noise.model == "schedule":
        noise = dataclasses.replace(noise, segments=tuple((n, (bad[s],)) for n, bad in noise.segments))
    return dataclasses.replace(scn, sensors=(scn.sensors[s],), noise=noise)


def training_scenario(scn: Scenario, s: int) -> Scenario:
    """What sensor s's codec trains on: s alone, and a fixed noise schedule replaced by the Markov chain
    between the same two regimes, so that short training rollouts see both (the codec takes W as input)."""
    one = single_sensor(scn, s)
    if one.noise.model == "schedule":
        one = dataclasses.replace(one, noise=dataclasses.replace(one.noise, model="markov", segments=()))
    return one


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


def random_rates(episodes: int, gen: torch.Generator, rates: tuple[float, ...] | None = None) -> torch.Tensor:
    """Bits per element per episode, uniform over `rates` (default 1..6; a fraction below 1 is time-shared,
    `PerEpisodeRate`)."""
    if rates is None:
        return torch.randint(1, MAX_BITS + 1, (episodes,), generator=gen)
    # whole bits stay integers: offline training indexes with them
    values = torch.as_tensor(rates, dtype=torch.float64 if time_shared(rates) else torch.int64)
    return values[torch.randint(0, len(rates), (episodes,), generator=gen)]


def check_rates(rates: tuple[float, ...]) -> tuple[float, ...]:
    """Whole bits per element 1..6, or a fraction in (0, 1): the share `equal` gives a sensor of a budget below
    one bit per element (R < S·N_z), sent as one bit in about every 1/e slots."""
    if not rates or any(not (0 < r < 1 or (r == int(r) and 1 <= r <= MAX_BITS)) for r in rates):
        raise ValueError(f"--rates: expected bits per element, whole 1..{MAX_BITS} or a fraction in (0, 1), "
                         f"got {list(rates)}")
    return tuple(int(r) if r == int(r) else float(r) for r in rates)


def _codec_pass(codec: Codec, data: Trajectories, r: torch.Tensor, t0: int = 0, window: int | None = None):
    """Decoded slots t0 .. t0+window−1; slots before t0 only warm the codec's state up (no gradient):
    truncated backpropagation through time over a window of a full-length episode."""
    T = data.y.shape[1]
    window = T - t0 if window is None else window
    enc, dec = codec.init_state(data.x[:, 0])
    for t in range(t0 + window):
        with torch.set_grad_enabled(t >= t0 and torch.is_grad_enabled()):
            q, enc = codec.encode(data.y[:, t], data.w[:, t], r, enc)
            d, dec = codec.decode(q, data.w[:, t], r, dec)
        if t >= t0:
            yield t, d


def l1_loss(codec: Codec, data: Trajectories, r: torch.Tensor, t0: int = 0, window: int | None = None) -> torch.Tensor:
    errs = [((data.y[:, t] - d.y_hat) ** 2).mean(-1) for t, d in _codec_pass(codec, data, r, t0, window)]
    return torch.stack(errs, 1).mean()


def l2_loss(codec: Codec, scn: Scenario, data: Trajectories, r: torch.Tensor, t0: int = 0,
            window: int | None = None) -> torch.Tensor:
    m, C = scn.plant().t, torch.as_tensor(scn.sensors[0].C)
    errs = []
    for t, d in _codec_pass(codec, data, r, t0, window):
        if t == 0:
            x_p, P_p = data.x_post[:, 0], data.P_post[:, 0]
        else:
            x_p, P_p = kf_predict(data.x_post[:, t], data.P_post[:, t], data.u_prev[:, t], data.x_des_prev[:, t], m)
        x_hat, _ = kf_update(x_p, P_p, [C], [d], [torch.ones_like(r, dtype=torch.bool)])
        errs.append(((data.x[:, t] - x_hat) ** 2).mean(-1))
    return torch.stack(errs, 1).mean()


class PerEpisodeRate(RatePolicy):
    """Each episode keeps its own rate e (one sensor): e bits every slot where e is whole; a fraction is
    time-shared by error diffusion (`policies.diffuse`), so e = 0.5 sends one bit every other slot, the
    schedule `equal` gives each of four one-element sensors at R = 2."""

    def __init__(self, e: torch.Tensor):
        self.e = e.to(torch.float64).unsqueeze(-1)

    def init_state(self, batch):
        return torch.zeros(batch, 1, dtype=torch.float64)

    def act(self, obs, acc):
        return diffuse(acc, self.e)


def loop_loss(level: str, codec: Codec, scn: Scenario, seed: int, episodes: int, slots: int, r: torch.Tensor,
              first_episode: int = 0, burn_in: int = 0, share: int = 1) -> torch.Tensor:
    """Mean of the level's per-slot loss over slots burn_in .. burn_in+slots−1 of closed-loop rollouts with the
    codec in the loop, backpropagated through time over those slots (the burn-in runs the same loop without
    gradient)."""
    return episode_losses(level, codec, scn, seed, episodes, slots, r, first_episode, burn_in, share).mean()


def episode_losses(level: str, codec: Codec, scn: Scenario, seed: int, episodes: int, slots: int, r: torch.Tensor,
                   first_episode: int = 0, burn_in: int = 0, share: int = 1) -> torch.Tensor:
    """`loop_loss` per episode, (E,): the gate pairs two codecs episode by episode on the same noise.
    share > 1: consecutive groups of `share` episodes take their group's first channel states and link losses
    (`shared_channels`)."""
    sys_ = System(scn, [codec], budget=0.0)
    tapes = shared_channels(draw_tapes(scn, seed, episodes, burn_in + slots, first_episode=first_episode), share)
    pol = PerEpisodeRate(r)
    st, acc = reset(sys_, torch.as_tensor(tapes.x0)), pol.init_state(episodes)
    cost = torch.zeros(episodes, dtype=torch.float64)
    for t in range(burn_in + slots):
        noise = slot_noise(tapes, t)
        rr, acc = pol.act(observation(st, noise.bad), acc)
        with torch.set_grad_enabled(t >= burn_in and torch.is_grad_enabled()):
            st, out = step(sys_, st, rr, noise)
        if t >= burn_in:  # L1: only where a codeword was decoded (a silent slot has no ŷ to score)
            cost = cost + {"L1": out.rec_err[:, 0] * out.sent[:, 0], "L2": out.est_err, "L3": out.cost}[level]
    return cost / slots


def shared_channels(tapes: Tapes, share: int) -> Tapes:
    """Groups of `share` consecutive episodes with the first one's noise states and link losses (their plant and
    sensor noise stay their own). With one r per group too (`group_rates`), a group's covariances, and all the
    skip path's per-row work that depends on them alone (`rows.per_distinct_row`), coincide: common random
    numbers for the channel, which cut that work `share`-fold at the price of fewer distinct channel histories
    per step."""
    if share <= 1:
        return tapes
    first = (np.arange(tapes.episodes) // share) * share
    return dataclasses.replace(tapes, bad=tapes.bad[first], lost=tapes.lost[first])


def group_rates(episodes: int, share: int, gen: torch.Generator, rates: tuple[int, ...] | None = None) -> torch.Tensor:
    """`random_rates` with one r per group of `share` consecutive episodes (share 1: `random_rates` itself, draw
    for draw)."""
    return random_rates(-(-episodes // share), gen, rates).repeat_interleave(share)[:episodes]


def y_scale(data: Trajectories) -> float:
    return float(np.sqrt(float(data.y.var())))


def time_shared(rates: tuple[float, ...] | None) -> tuple[float, ...]:
    """The training rates below one bit per element (time-shared): the held-out check and the gate add them."""
    return tuple(sorted(r for r in rates or () if r < 1))


def heldout_rates(n: int, fractions: tuple[float, ...] = ()) -> torch.Tensor:
    """r = 1..6 in turn (and the time-shared fractions trained, before them) over n held-out episodes."""
    if not fractions:
        return torch.arange(n) % MAX_BITS + 1
    cycle = torch.tensor([*fractions, *range(1, MAX_BITS + 1)], dtype=torch.float64)
    return cycle[torch.arange(n) % len(cycle)]


def level_loss(level: str, codec: Codec, scn: Scenario, data: Trajectories | None, r: torch.Tensor,
               seed: int, first_episode: int, t0: int, window: int, share: int = 1) -> torch.Tensor:
    """The level's loss over slots t0 .. t0+window−1 of full-length episodes (earlier slots: burn-in);
    offline on `data` where it is given, else closed loop (`share`: `shared_channels`)."""
    if data is None:
        return loop_loss(level, codec, scn, seed, len(r), window, r, first_episode=first_episode, burn_in=t0,
                         share=share)
    if level == "L1":
        return l1_loss(codec, data, r, t0, window)
    if level == "L2":
        return l2_loss(codec, scn, data, r, t0, window)
    raise ValueError("L3 trains only in closed loop")


def sees_controlled(scn: Scenario) -> bool:
    """Whether the one sensor of `scn` sees a controlled state (else its codec cannot move the LQR cost)."""
    return bool(np.any(scn.sensors[0].C[:, scn.plant().ctl] != 0))


def by_rate(codec: Codec, scn: Scenario, episodes: int, seed: int = CODEC_HELDOUT_SEED) -> dict[str, dict[str, float]]:
    """Full-length closed-loop metrics of a one-sensor codec at each r = 1..6 (no gradient), keyed by bits per slot."""
    out = {}
    for r in range(1, MAX_BITS + 1):
        ro = evaluate(System(scn, [codec], budget=float(codec.n_z * r)), Fixed(r, 1), episodes, seed)
        out[str(codec.n_z * r)] = {"lqr_cost": float(ro.cost.mean()), "est_mse": float(ro.est.mean()),
                                   "rec_mse": float(ro.rec.mean())}
    return out

