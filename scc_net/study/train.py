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
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from scc_net.core.codec import Codec

from scc_net.codecs.linear import Uncompressed
from scc_net.rate.gate import GATE_SEED, GATE_SEMS, paired_gate
from scc_net.core.kalman import kf_predict, kf_update
from scc_net.codecs.kalman_aided import MEMORY
from scc_net.core.policy import RatePolicy
from scc_net.rate.policies import diffuse
from scc_net.core.provenance import git_state
from scc_net.core.rng import Tapes, draw_tapes
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.core.sim import System, noise_variance, observation, reset, slot_noise, step

if TYPE_CHECKING:
    from scc_net.codecs.kalman_aided import KalmanAided

LEVELS = ("L1", "L2", "L3")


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


# ---------------------------------------------------------------- the training loop behind `scc-net train codec`

HELDOUT_SEED = 2**31 - 2  # held-out episodes, disjoint from every run seed's streams
DEFAULT_STEPS = {"L1": 300, "L2": 200, "L3": 300}
DEFAULT_LR = {"L1": 1e-3, "L2": 3e-4, "L3": 3e-4}


@dataclasses.dataclass
class TrainConfig:
    scenario: str
    sensor: int
    arch: str
    level: str
    size: str = "small"
    steps: int | None = None  # None: DEFAULT_STEPS[level]
    seed: int = 1
    batch: int = 64
    slots: int = 100  # backpropagation window, at a random offset in a full-length episode (truncated BPTT)
    pool: int = 256  # L1/L2: uncompressed full-length training episodes collected once
    lr: float | None = None
    eval_every: int = 50
    heldout: int = 36  # held-out episodes (r = 1..6, six each)
    gate_episodes: int = 128  # Kalman-aided: the gate's paired episodes per rate (`gate_rates`, seed GATE_SEED)
    rates: tuple[float, ...] | None = None  # bits per element drawn for training episodes (None: 1..6; `check_rates`)
    init: str = "auto"  # auto | none | kae | PATH  (auto: the level below for gru/ae; the skip path alone for kgru/kae)
    data: str = "auto"  # auto | offline | closed-loop  (L1/L2; auto: offline for gru/ae, closed loop for kgru/kae)
    base: str | None = None  # kgru/kae: the skip path, `models.SKIP_SCHEMES` (None: `models.skip_scheme`)
    burn_in: int | None = None  # most slots before the window (None: anywhere in the episode for gru/ae, 50 for kgru/kae)
    share: int = 1  # closed loop: episodes per group sharing channel states, link losses and r (`shared_channels`)
    memory: str | None = None  # kgru: where its GRU sits (`kalman_aided.Corrector`; None: beside from a kae, else path)

    def __post_init__(self) -> None:
        from scc_net.codecs.models import ARCHS, KALMAN_AIDED
        if self.arch not in ARCHS:
            raise ValueError(f"--arch: expected one of {', '.join(ARCHS)}, got {self.arch!r}")
        if self.burn_in is None and self.arch in KALMAN_AIDED:
            self.burn_in = 50  # the skip path's covariances settle within tens of slots
        if self.rates is not None:
            self.rates = check_rates(tuple(self.rates))
        if self.memory is not None and self.memory not in MEMORY:
            raise ValueError(f"--memory: expected one of {', '.join(MEMORY)}, got {self.memory!r}")
        if self.data not in ("auto", "offline", "closed-loop"):
            raise ValueError(f"--data: expected auto, offline or closed-loop, got {self.data!r}")
        if self.level not in LEVELS:
            raise ValueError(f"--level: expected one of {', '.join(LEVELS)}, got {self.level!r}")
        self.steps = DEFAULT_STEPS[self.level] if self.steps is None else self.steps
        self.lr = DEFAULT_LR[self.level] if self.lr is None else self.lr
        if self.fractions and not closed_loop(self):
            raise ValueError(f"--rates: a fraction of a bit ({', '.join(map(str, self.fractions))}) is time-shared "
                             "in closed-loop training only (--data offline codes every slot)")
        if self.share != 1 and not closed_loop(self):
            raise ValueError(f"--share: groups share channels only in closed-loop training, not offline (got {self.share})")
        for k in ("steps", "batch", "slots", "pool", "eval_every", "heldout", "gate_episodes", "share"):
            if getattr(self, k) < (0 if k == "steps" else 1):
                raise ValueError(f"--{k.replace('_', '-')}: expected a positive integer, got {getattr(self, k)}")


    @property
    def fractions(self) -> tuple[float, ...]:
        return time_shared(self.rates)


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


def closed_loop(cfg: "TrainConfig") -> bool:
    """Whether this configuration trains on closed-loop rollouts (else on offline uncompressed data)."""
    from scc_net.codecs.models import KALMAN_AIDED
    if cfg.level == "L3" or cfg.data == "closed-loop":
        return True
    return cfg.data == "auto" and cfg.arch in KALMAN_AIDED


def sees_controlled(scn: Scenario) -> bool:
    return bool(np.any(scn.sensors[0].C[:, :4] != 0))


def evaluate(codec: Codec, scn: Scenario, episodes: int, seed: int = HELDOUT_SEED) -> dict[str, dict[str, float]]:
    """Full-length closed-loop metrics of a one-sensor codec at each r = 1..6 (no gradient)."""
    from scc_net.core.policy import Fixed
    from scc_net.core.sim import evaluate as run_heldout
    out = {}
    for r in range(1, MAX_BITS + 1):
        ro = run_heldout(System(scn, [codec], budget=float(codec.n_z * r)), Fixed(r, 1), episodes, seed)
        out[str(codec.n_z * r)] = {"lqr_cost": float(ro.cost.mean()), "est_mse": float(ro.est.mean()),
                                   "rec_mse": float(ro.rec.mean())}
    return out


def gate_rates(codec: KalmanAided, level: str, scn: Scenario, episodes: int,
               seed: int = GATE_SEED, fractions: tuple[float, ...] = ()) -> dict[str, dict]:
    """Switch a Kalman-aided codec's corrections on at a rate only where they lower the level's held-out
    closed-loop loss significantly, and off (the skip path, bit for bit) elsewhere.

    At each r, `episodes` episodes of the gate's own seed (not the ones that picked the checkpoint, whose
    gains would be flattered by the pick) run twice on the same noise, corrections off and on; the gain is
    the mean over episodes of (skip path − corrected). On iff gain > 0 and gain > GATE_SEMS · its standard
    error (of the paired difference): a mean that is merely lower let noise through (README, Kalman-aided
    codecs). Returns, per r, both mean losses, the gain, its SEM and the decision.

    `fractions` (time-shared training rates below one bit, `PerEpisodeRate`) send their bits at r = 1 too, so
    r = 1's gate weighs them with r = 1 itself: `episodes` episodes of each schedule, the gain and its SEM
    over all of them pooled, and on only if, besides, no schedule alone loses significantly (gain below
    −GATE_SEMS SEM): one rate's gain never buys another's loss. Their own numbers are kept under `by_rate`.
    """
    out = {}
    with torch.no_grad():
        for r in range(1, MAX_BITS + 1):
            schedules = (*fractions, r) if r == 1 else (r,)
            loss = {on: [] for on in (False, True)}
            for on in (False, True):
                codec.active[r] = on
                for e in schedules:
                    loss[on].append(episode_losses(level, codec, scn, seed, episodes, scn.slots,
                                                   torch.full((episodes,), e)))
            skip, corrected = torch.cat(loss[False]), torch.cat(loss[True])
            g = paired_gate(skip, corrected)
            each = {str(e): paired_gate(a, b) for e, a, b in zip(schedules, loss[False], loss[True])}
            g["on"] = g["on"] and all(v["gain"] >= -GATE_SEMS * v["gain_sem"] for v in each.values())
            codec.active[r] = g["on"]
            out[str(r)] = {"skip_path": float(skip.mean()), "corrected": float(corrected.mean()), **g}
            if len(schedules) > 1:
                out[str(r)]["by_rate"] = {e: {"skip_path": float(a.mean()), "corrected": float(b.mean()),
                                              "gain": v["gain"], "gain_sem": v["gain_sem"]}
                                          for (e, v), a, b in zip(each.items(), loss[False], loss[True])}
    return out


def regate(path: Path, argv: list[str] | None = None) -> dict:
    """Re-run the per-rate gate of a trained Kalman-aided checkpoint without retraining (the weights stay),
    on the gate's own episodes (its card's `gate_eval`; a card from before it: `TrainConfig.gate_episodes` of
    GATE_SEED, not the episodes that picked the weights), and save the checkpoint with the new
    gates; the card's `gate` and `heldout_eval` are replaced, the old gate is kept under `regated`, with the
    command and commit.
    For checkpoints gated by an older rule, or trained before gates existed (corrections on everywhere)."""
    import json

    from scc_net.codecs import models
    from scc_net.core.scenario import load

    path = Path(path)
    card_path = path.with_suffix(".json")
    if not card_path.is_file():
        raise ValueError(f"{path}: no card {card_path.name} beside it (regate needs its held-out episodes)")
    card = json.loads(card_path.read_text())
    if card.get("arch") not in models.KALMAN_AIDED:
        raise ValueError(f"{path}: a {card.get('arch')} codec; only {', '.join(models.KALMAN_AIDED)} have gates")
    full = load(card["config"]["scenario"])
    codec, meta = models.load(path, full, card["sensor"])
    scn = training_scenario(full, card["sensor"])
    ge = card.get("gate_eval") or {"episodes": TrainConfig.gate_episodes, "seed": GATE_SEED}  # older cards: today's
    episodes, seed = ge["episodes"], ge["seed"]
    before = card.get("gate")
    gate = gate_rates(codec, card["level"], scn, episodes, seed,
                      time_shared(card["config"].get("rates")))
    models.save(path, codec, meta)
    commit, dirty = git_state()
    card["gate"], card["gate_eval"] = gate, {"episodes": episodes, "seed": seed}
    held = card["heldout_eval"]
    held["by_bits_per_slot"] = evaluate(codec, scn, held["episodes"], held["seed"])
    card["regated"] = {
        "command": "scc-net " + " ".join(argv) if argv else None, "git_commit": commit, "git_dirty": dirty,
        "rule": f"on iff the paired held-out gain > 0 and > {GATE_SEMS:g} SEM (train.gate_rates)",
        "gate_before": before,  # None: trained before per-rate gates, corrections on at every rate
    }
    models.write_card(path, card)
    return card


def train_codec(cfg: TrainConfig, out: Path, progress: bool = True, argv: list[str] | None = None) -> dict:
    """Train one sensor's codec at one level; resumable from <out>/s<k>.ckpt, writes s<k>.pt + card + curve."""
    import time

    from tqdm import tqdm

    from scc_net.codecs import models
    from scc_net.core.scenario import load

    full = load(cfg.scenario)
    if not 0 <= cfg.sensor < full.S:
        raise ValueError(f"--sensor: expected 0..{full.S - 1} for {full.name!r}, got {cfg.sensor}")
    scn = training_scenario(full, cfg.sensor)
    scheme = models.scheme_name(cfg.arch, cfg.level)
    path = Path(out) / full.name / scheme / f"s{cfg.sensor}.pt"
    ckpt = path.with_suffix(".ckpt")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    data = held = None
    if not closed_loop(cfg):
        data = collect(scn, cfg.seed, cfg.pool, scn.slots)
        held = collect(scn, HELDOUT_SEED, cfg.heldout, scn.slots)
    window = min(cfg.slots, scn.slots)
    init_from = None
    kalman_aided = cfg.arch in models.KALMAN_AIDED
    memory = cfg.memory or "path"  # a fresh kgru's (`kalman_aided.Corrector`), unless told
    if cfg.init == "auto" and cfg.level != "L1" and not kalman_aided:
        lower = path.parent.parent / models.scheme_name(cfg.arch, LEVELS[LEVELS.index(cfg.level) - 1]) / path.name
        init_from = lower if lower.is_file() else None
    elif cfg.init == "kae":  # a kgru from the trained kae of its level beside it in --out
        init_from = path.parent.parent / models.scheme_name("kae", cfg.level) / path.name
        if cfg.arch != "kgru" or not init_from.is_file():
            raise ValueError(f"--init kae: for --arch kgru with a trained kae in --out ({init_from}); "
                             f"got --arch {cfg.arch}" + ("" if init_from.is_file() else ", and no such file"))
    elif cfg.init not in ("auto", "none"):
        init_from = Path(cfg.init)
    if init_from is not None:
        codec, init_meta = models.load(init_from, full, cfg.sensor)
        if cfg.arch == "kgru" and init_meta["arch"] in models.KALMAN_AIDED:
            has = models.memory_of(init_meta)
            if cfg.memory not in (None, has):
                raise ValueError(f"--init {init_from}: gives a kgru with its memory {has}, not --memory {cfg.memory}")
            memory = has
        if (init_meta["arch"], cfg.arch) == ("kae", "kgru") and init_meta["size"] == cfg.size:
            codec = models.kgru_from_kae(codec, init_meta, full, cfg.sensor)  # that kae plus a memory at zero
        elif (init_meta["arch"], init_meta["size"]) != (cfg.arch, cfg.size):
            raise ValueError(f"--init {init_from}: a {init_meta['arch']}/{init_meta['size']} codec, "
                             f"expected {cfg.arch}/{cfg.size}" + (" or a kae of that size" if cfg.arch == "kgru" else ""))
        if kalman_aided:
            codec.active.fill_(True)  # train at every rate; the gate at the end decides afresh
        codec.train().requires_grad_(True)
        if not kalman_aided:
            codec.learned_w = cfg.level != "L1"
        scale = init_meta["y_scale"]
    elif kalman_aided:  # a fresh one is its skip path, bit for bit
        scale = 1.0
        codec = models.build_codec(models.meta_for(full, cfg.sensor, cfg.arch, cfg.size, cfg.level, scale,
                                                   cfg.base, memory), scn, 0)
    else:  # a fresh codec's input scale: from the training pool, or (L3) a small uncompressed sample
        scale = y_scale(data if data is not None else collect(scn, cfg.seed, 64, scn.slots))
        codec = models.LearnedCodec(scn.sensors[0].n_y, scn.sensors[0].n_z, size=cfg.size,
                                    recurrent=models.ARCHS[cfg.arch], y_scale=scale, learned_w=cfg.level != "L1")
    meta = models.meta_for(full, cfg.sensor, cfg.arch, cfg.size, cfg.level, scale,
                           init_meta.get("base") if init_from is not None else cfg.base, memory)
    codec.train()
    note = None
    steps = cfg.steps
    if cfg.level == "L3" and not sees_controlled(scn):
        # The LQR cost does not depend on a sensor that sees only the autonomous vehicle: its L3 gradient
        # is zero up to rounding, which Adam would amplify into noise. Keep the initial weights.
        note = "sensor sees only the autonomous vehicle: the L3 loss does not depend on its codec; weights = init"
        steps = 0
    opt = torch.optim.Adam(codec.parameters(), lr=cfg.lr)
    curve: list[dict] = []
    step, wall, best = 0, 0.0, None
    if ckpt.is_file():
        blob = models.torch_file(ckpt, "training checkpoint")
        if blob["config"] != dataclasses.asdict(cfg):
            raise ValueError(f"{ckpt}: a checkpoint of a different configuration; delete it or use the same "
                             f"arguments ({blob['config']})")
        codec.load_state_dict(blob["model"])
        opt.load_state_dict(blob["opt"])
        gen.set_state(blob["gen"])
        torch.set_rng_state(blob["torch_rng"])
        step, curve, wall, best = blob["step"], blob["curve"], blob["wall"], blob.get("best")
        print(f"train: resuming {ckpt} at step {step}", file=sys.stderr)
    h_rates = heldout_rates(cfg.heldout, cfg.fractions)

    def heldout_loss() -> float:
        with torch.no_grad():
            return float(level_loss(cfg.level, codec, scn, held, h_rates, HELDOUT_SEED, 0, 0, scn.slots))

    # A Kalman-aided codec ships its best held-out weights, and step 0 (its skip path) is a candidate:
    # training can only improve on the classical code, as measured on the held-out episodes.
    if kalman_aided and not curve:
        curve.append({"step": 0, "train_loss": float("nan"), "heldout_loss": heldout_loss(), "wall_s": 0.0})
        best = {"step": 0, "heldout_loss": curve[0]["heldout_loss"],
                "model": {k: v.clone() for k, v in codec.state_dict().items()}}
    max_t0 = scn.slots - window if cfg.burn_in is None else min(cfg.burn_in, scn.slots - window)

    bar = tqdm(total=steps, initial=step, desc=f"train {scheme} s{cfg.sensor}", unit="step", file=sys.stderr,
               disable=not progress)
    start = time.perf_counter() - wall
    while step < steps:
        r = group_rates(cfg.batch, cfg.share, gen, cfg.rates)  # share 1: random_rates, the same draws
        idx = torch.randint(0, cfg.pool, (cfg.batch,), generator=gen)
        batch = None if data is None else Trajectories(**{k: v[idx] for k, v in dataclasses.asdict(data).items()})
        t0 = int(torch.randint(0, max_t0 + 1, (), generator=gen))
        loss = level_loss(cfg.level, codec, scn, batch, r, cfg.seed, step * cfg.batch, t0, window, cfg.share)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(codec.parameters(), 1.0)
        opt.step()
        step += 1
        bar.update()
        bar.set_postfix(loss=f"{loss.item():.4g}")
        if step % cfg.eval_every == 0 or step == steps:
            curve.append({"step": step, "train_loss": loss.item(), "heldout_loss": heldout_loss(),
                          "wall_s": time.perf_counter() - start})
            if best is not None and curve[-1]["heldout_loss"] < best["heldout_loss"]:
                best = {"step": step, "heldout_loss": curve[-1]["heldout_loss"],
                        "model": {k: v.clone() for k, v in codec.state_dict().items()}}
            tmp = ckpt.with_suffix(".tmp")
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"config": dataclasses.asdict(cfg), "model": codec.state_dict(), "opt": opt.state_dict(),
                        "gen": gen.get_state(), "torch_rng": torch.get_rng_state(), "step": step, "curve": curve,
                        "wall": time.perf_counter() - start, "best": best}, tmp)
            tmp.replace(ckpt)
    bar.close()
    wall = time.perf_counter() - start
    gate = None
    if best is not None:
        codec.load_state_dict(best["model"])
    if kalman_aided:
        gate = gate_rates(codec, cfg.level, scn, cfg.gate_episodes, fractions=cfg.fractions)
    codec.eval()
    models.save(path, codec, meta)
    commit, dirty = git_state()
    card = {
        "scheme": scheme, **{k: meta[k] for k in ("scenario", "sensor", "arch", "size", "level", "n_y", "n_z")},
        **({"base": meta["base"]} if "base" in meta else {}),  # a Kalman-aided codec's skip path
        "command": "scc-net " + " ".join(argv) if argv else None, "seed": cfg.seed, "git_commit": commit,
        "git_dirty": dirty,  # scc_net/ had uncommitted changes when this was trained
        "config": dataclasses.asdict(cfg), "init_from": str(init_from) if init_from else None,
        "steps": steps, "wall_time_s": round(wall, 1),
        "parameters": sum(p.numel() for p in codec.parameters()),
        # the last evaluation already measured the final weights; only an untrained L1/L2 codec needs one
        "final_heldout_loss": (best["heldout_loss"] if best is not None else curve[-1]["heldout_loss"] if curve
                               else (heldout_loss() if cfg.level != "L3" else None)),
        "shipped_step": best["step"] if best is not None else steps,  # the weights shipped: best held-out
        "gate": gate,  # Kalman-aided: per rate, the held-out losses of the skip path and the corrections, the paired gain
        "gate_eval": {"episodes": cfg.gate_episodes, "seed": GATE_SEED} if gate else None,
        "heldout_eval": {"episodes": cfg.heldout, "seed": HELDOUT_SEED, "slots": scn.slots,
                         "by_bits_per_slot": evaluate(codec, scn, cfg.heldout)},
        "note": note,
    }
    models.write_card(path, card)
    _write_curve(path, curve, f"{full.name} {scheme} sensor {cfg.sensor} ({cfg.size})")
    ckpt.unlink(missing_ok=True)
    return card


def _write_curve(path: Path, curve: list[dict], title: str) -> None:
    import csv

    from scc_net.record.plots import plt
    with open(path.with_suffix(".curve.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["step", "train_loss", "heldout_loss", "wall_s"])
        w.writeheader()
        w.writerows(curve)
    if not curve:
        return
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([c["step"] for c in curve], [c["train_loss"] for c in curve], label="train (last batch)")
    ax.plot([c["step"] for c in curve], [c["heldout_loss"] for c in curve], label="held-out (r = 1..6)")
    ax.set(xlabel="step", ylabel="loss", yscale="log", title=title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path.with_suffix(".curve.png"), dpi=110)
    plt.close(fig)
