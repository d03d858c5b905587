"""Training a rate agent (`agent.Agent`) with recurrent PPO, CleanRL-style.

One agent per semantic level, conditioned on the budget R so that it serves every budget: each training
episode draws R from the configured budgets. Rollouts of `num_steps` slots from `num_envs` episodes of
`RateVectorEnv`; GAE(γ, λ); clipped surrogate; the old policy (the log-probabilities the ratio ρ_t is
taken against) is refreshed from the current weights every `e_update` epochs.

`init="greedy"` (the default) starts from the level's model-based allocator instead of from nothing,
`init="equal"` from equal allocation (the best classical answer for L1's reconstruction error): the agent
also sees that teacher's proposal (one-hot; it adds to the logits with a learned gain κ), its actor is
first trained by behaviour cloning on the teacher's actions and its critic on their returns, and only
then does PPO fine-tune it. The clone is saved as clone.pt and is a candidate for the shipped weights like
every evaluation after it, so training can only improve on it (on the held-out episodes). The shipped
weights are then gated per budget (`gate_agent.gate_budgets`): deployed where they beat the teacher on
episodes of the gate's own by more than 2 SEM, the teacher bit for bit elsewhere. `init="none"` is the
paper's recipe.
"""
from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from scc_net.core.levels import episode_loss
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.core.scenario import load as load_scenario
from scc_net.core.seeds import CLONE_EPISODE0, GATE_SEED, RATE_HELDOUT_SEED
from scc_net.core.sim import evaluate
from scc_net.core.training import Curve, Line, Panel, Run, provenance
from scc_net.rate.agent import FORMAT, Agent, PPOPolicy, at_budgets, dist, per_budget, save_agent
from scc_net.rate.envs import RateVectorEnv, n_features
from scc_net.rate.gate_agent import GATE_EPISODES, gate_budgets, gate_card
from scc_net.rate.registry import agent_name, teacher

BUDGETS = (2.0, 4.0, 8.0, 12.0, 16.0)  # bits per slot over all sensors: paper-multi's from 1/2 to 4 per sensor
EVAL_BUDGET = 4.0  # the budget the curve shows


@dataclass
class PPOConfig:
    scenario: str = "paper-multi"
    level: str = "L3"
    codecs: str = "level"  # the level's own Kalman-aided codecs (kgru-l*), or a scheme such as dpcm
    budgets: tuple[float, ...] = BUDGETS
    episodes: int = 40  # training episodes per environment (total slots = episodes · num_envs · T)
    seed: int = 1
    num_envs: int = 32
    num_steps: int = 25  # slots per rollout; must divide the horizon
    hidden: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    update_epochs: int = 4
    e_update: int = 2  # refresh the old policy every E_update epochs
    num_minibatches: int = 4
    clip_coef: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    eval_every: int = 5  # episodes
    eval_episodes: int = 16
    anneal_lr: bool = True  # linearly to 0 over the run (CleanRL's default)
    horizon: int | None = None  # slots per episode (default: the scenario's)
    init: str = "greedy"  # a teacher to clone first ("greedy": the level's greedy allocator, "equal"); "none": the paper's
    bc_episodes: int = 4  # cloning episodes of every environment, the teacher driving
    bc_lr: float = 3e-4  # cloning's own Adam (PPO's starts fresh after it, at `lr`)
    kappa0: float = 5.0  # initial gain on the teacher's one-hot proposal: p(its rate) ≈ 0.96 before cloning
    gate_episodes: int = GATE_EPISODES  # per budget, for the deployed agent's gate (`gate_agent.gate_budgets`)


class RunningStd:
    """Std of the discounted return, to scale rewards (gymnasium's NormalizeReward)."""

    def __init__(self, gamma: float, n: int):
        self.gamma, self.ret = gamma, np.zeros(n)
        self.count, self.mean, self.m2 = 1e-4, 0.0, 0.0

    def __call__(self, reward: np.ndarray) -> np.ndarray:
        self.ret = self.ret * self.gamma + reward
        for x in self.ret:  # Welford
            self.count += 1
            d = x - self.mean
            self.mean += d / self.count
            self.m2 += d * (x - self.mean)
        return reward / np.sqrt(self.m2 / self.count + 1e-8)

    def state(self) -> dict:
        return {"ret": self.ret.tolist(), "count": float(self.count), "mean": float(self.mean), "m2": float(self.m2)}

    def load(self, d: dict) -> None:
        self.ret, self.count, self.mean, self.m2 = np.array(d["ret"]), d["count"], d["mean"], d["m2"]


@dataclass
class Learner:
    """What a training run steps and updates."""

    cfg: PPOConfig
    envs: RateVectorEnv
    agent: Agent
    opt: torch.optim.Optimizer
    gen: torch.Generator
    norm: RunningStd


class Chunk(NamedTuple):
    """`num_steps` slots of every environment: the GRU state before them, then (slots, envs, ...) tensors."""

    h0: torch.Tensor
    obs: torch.Tensor
    act: torch.Tensor
    logp: torch.Tensor
    val: torch.Tensor
    rew: torch.Tensor  # scaled by the running std of the return


def gae(rew: torch.Tensor, val: torch.Tensor, next_value: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """GAE(γ, λ) advantages of one rollout (T, E): no episode ends inside it, truncation bootstraps."""
    adv = torch.zeros_like(rew)
    last = torch.zeros_like(next_value)
    for k in reversed(range(rew.shape[0])):
        nv = next_value if k == rew.shape[0] - 1 else val[k + 1]
        last = rew[k] + gamma * nv - val[k] + gamma * lam * last
        adv[k] = last
    return adv


def collect(lr: Learner, obs: np.ndarray, h: torch.Tensor, stats: dict, sample: bool = True):
    """One chunk from `obs`: the agent samples the actions, or (sample=False) the teacher's proposal is taken.
    Returns (chunk, its GAE advantages, the next observation, the GRU state after it); `stats` gathers
    training's numbers."""
    envs, ns = lr.envs, lr.cfg.num_steps
    E, S = envs.num_envs, envs.scn.S
    h0 = h.clone()
    b_obs = torch.zeros(ns, E, obs.shape[-1])
    b_act = torch.zeros(ns, E, S, dtype=torch.int64)
    b_logp, b_val, b_rew = (torch.zeros(ns, E) for _ in range(3))
    for k in range(ns):
        o = torch.as_tensor(obs)
        with torch.no_grad():
            logits, value, h = lr.agent(o.unsqueeze(0), h)
        if sample:
            d = dist(logits[0])
            a = torch.multinomial(d.probs.reshape(-1, MAX_BITS + 1), 1, generator=lr.gen).reshape(E, S)
            b_logp[k] = d.log_prob(a).sum(-1)
        else:
            a = envs.proposal
        obs, rew, _, _, info = envs.step(a.numpy())
        b_obs[k], b_act[k], b_val[k] = o, a, value[0]
        b_rew[k] = torch.as_tensor(lr.norm(rew), dtype=torch.float32)
        stats["return"] += float(rew.mean())
        stats["loss"].append(info["loss"].mean())
        stats["bits_over_R"].append((info["bits"].sum(-1) / envs.R.numpy()).mean())
    with torch.no_grad():  # bootstrap from the next (or, at truncation, the final) observation
        next_value = lr.agent(torch.as_tensor(obs).unsqueeze(0), h)[1][0]
    adv = gae(b_rew, b_val, next_value, lr.cfg.gamma, lr.cfg.gae_lambda)
    return Chunk(h0, b_obs, b_act, b_logp, b_val, b_rew), adv, obs, h


def _step(lr: Learner, opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    opt.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(lr.agent.parameters(), lr.cfg.max_grad_norm)
    opt.step()


def ppo_update(lr: Learner, c: Chunk, adv: torch.Tensor) -> None:
    """`update_epochs` epochs of minibatches of whole environment sequences, the GRU re-run from h0."""
    cfg, agent = lr.cfg, lr.agent
    E = c.obs.shape[1]
    mb_envs = E // cfg.num_minibatches
    ret = adv + c.val
    old_logp = c.logp.clone()
    for epoch in range(cfg.update_epochs):
        if epoch and epoch % cfg.e_update == 0:  # θ_old ← θ
            with torch.no_grad():
                old_logp = dist(agent(c.obs, c.h0)[0]).log_prob(c.act).sum(-1)
        perm = torch.randperm(E, generator=lr.gen)
        for i in range(cfg.num_minibatches):
            idx = perm[i * mb_envs:(i + 1) * mb_envs]
            logits, value, _ = agent(c.obs[:, idx], c.h0[:, idx])
            d = dist(logits)
            ratio = (d.log_prob(c.act[:, idx]).sum(-1) - old_logp[:, idx]).exp()
            mb_adv = adv[:, idx]
            mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            pg = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
            v_loss = 0.5 * ((value - ret[:, idx]) ** 2).mean()
            entropy = d.entropy().sum(-1).mean()
            _step(lr, lr.opt, pg - cfg.ent_coef * entropy + cfg.vf_coef * v_loss)


def ppo_episode(lr: Learner, episode: int) -> dict:
    """Training episode `episode` of every environment (the same noise whether the run was resumed or not)."""
    cfg, envs = lr.cfg, lr.envs
    if cfg.anneal_lr:
        lr.opt.param_groups[0]["lr"] = cfg.lr * (1.0 - episode / cfg.episodes)
    obs, _ = envs.reset(seed=cfg.seed, options={"episode": episode})
    h = lr.agent.init_hidden(envs.num_envs)
    stats: dict = {"return": 0.0, "loss": [], "bits_over_R": []}
    for _ in range(envs.T // cfg.num_steps):
        chunk, adv, obs, h = collect(lr, obs, h, stats)
        ppo_update(lr, chunk, adv)
        h = h.detach()
    return {"episode": episode + 1, "env_slots": (episode + 1) * envs.num_envs * envs.T, "train_return": stats["return"],
            "train_loss": float(np.mean(stats["loss"])), "train_bits_over_R": float(np.mean(stats["bits_over_R"]))}


def clone_teacher(lr: Learner, progress: bool) -> None:
    """Behaviour cloning: the teacher drives every environment for `bc_episodes`; the actor learns its rates
    (cross-entropy) and the critic the TD(λ) return of them, so PPO starts from the teacher with a critic that
    knows it."""
    cfg, envs, agent = lr.cfg, lr.envs, lr.agent
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.bc_lr, eps=1e-5)
    for ep in tqdm(range(cfg.bc_episodes), desc=f"clone {cfg.init}", unit="episode", file=sys.stderr, disable=not progress):
        obs, _ = envs.reset(seed=cfg.seed, options={"episode": CLONE_EPISODE0 + ep})
        h = agent.init_hidden(envs.num_envs)
        chunks, stats = [], {"return": 0.0, "loss": [], "bits_over_R": []}
        for _ in range(envs.T // cfg.num_steps):
            chunk, adv, obs, h = collect(lr, obs, h, stats, sample=False)
            chunks.append((chunk, adv + chunk.val))
        for _ in range(cfg.update_epochs):
            for i in torch.randperm(len(chunks), generator=lr.gen).tolist():
                c, ret = chunks[i]
                for idx in torch.randperm(envs.num_envs, generator=lr.gen).chunk(cfg.num_minibatches):
                    logits, value, _ = agent(c.obs[:, idx], c.h0[:, idx])
                    ce = -dist(logits).log_prob(c.act[:, idx]).sum(-1).mean()
                    _step(lr, opt, ce + cfg.vf_coef * 0.5 * ((value - ret[:, idx]) ** 2).mean())


def heldout(agent: Agent, cfg: PPOConfig, scn: Scenario, budgets: tuple[float, ...] | None = None
            ) -> dict[float, dict[str, float]]:
    """Held-out episodes, `eval_episodes` per budget and every budget in one batch (`sim.evaluate`)."""
    budgets = tuple(budgets or cfg.budgets)
    T, n = cfg.horizon or scn.slots, cfg.eval_episodes
    sys_, R = at_budgets(scn, cfg.level, cfg.codecs, budgets, n)
    ro = evaluate(sys_, PPOPolicy(agent, cfg.level, R, T, scn, teacher(cfg.init), sys_.codecs), len(R),
                  RATE_HELDOUT_SEED, T)
    parts = {k: per_budget(v, budgets, n) for k, v in (
        ("loss", episode_loss(cfg.level, ro)), ("lqr_cost", ro.cost), ("est_mse", ro.est), ("rec_mse", ro.rec),
        ("bits_per_slot", ro.bits.sum(-1)))}
    return {b: {k: float(parts[k][i][1].mean()) for k in parts} for i, b in enumerate(budgets)}


def score(heldout: dict[float, dict[str, float]]) -> float:
    """What selects the shipped weights: the mean over budgets of log(level loss), so every budget counts alike."""
    return float(np.mean([np.log(max(v["loss"], 1e-12)) for v in heldout.values()]))


def eval_budget(cfg: PPOConfig) -> float:
    return EVAL_BUDGET if EVAL_BUDGET in cfg.budgets else cfg.budgets[0]


def evaluate_and_checkpoint(run: Run, lr: Learner, scn: Scenario, row: dict) -> None:
    """Held-out evaluation of the current weights (a candidate for shipping), then a resumable checkpoint."""
    lr.agent.eval()
    by_budget = heldout(lr.agent, lr.cfg, scn)
    row.update({f"heldout_{k}": v for k, v in by_budget[eval_budget(lr.cfg)].items()}, heldout_score=score(by_budget))
    row["heldout_by_budget"] = {f"{b:g}": v for b, v in by_budget.items()}
    lr.agent.train()
    run.extra["norm"] = lr.norm.state()
    run.evaluated(row, row["heldout_score"])


def _setup(cfg: PPOConfig, scn: Scenario) -> Learner:
    taught = teacher(cfg.init)
    # No budget guard in training: the virtual-queue penalty is what teaches the agent the budget (paper);
    # the guard is a deployment safety net (`PPOPolicy`), so its trimming never decides the allocation.
    envs = RateVectorEnv(scn, cfg.level, cfg.num_envs, cfg.budgets, cfg.codecs, horizon=cfg.horizon, guard=False,
                         teacher=taught)
    if envs.T % cfg.num_steps:
        raise ValueError(f"num_steps: must divide the horizon T = {envs.T}, got {cfg.num_steps}")
    aided = taught is not None
    agent = Agent(n_features(cfg.level, scn.S, scn.n_x, aided), scn.S, cfg.hidden, aided, cfg.kappa0)
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.lr, eps=1e-5)
    return Learner(cfg, envs, agent, opt, torch.Generator().manual_seed(cfg.seed), RunningStd(cfg.gamma, cfg.num_envs))


def train_rate(cfg: PPOConfig, out: Path, progress: bool = True, argv: list[str] | None = None,
               scn: Scenario | None = None) -> dict:
    """Train one agent; resumable from <out>/<scenario>/<name>/agent.ckpt. `scn` overrides cfg.scenario."""
    torch.manual_seed(cfg.seed)
    scn = scn or load_scenario(cfg.scenario)
    lr = _setup(cfg, scn)
    name = agent_name(cfg.level, cfg.codecs, cfg.init)
    path = Path(out) / scn.name / name / "agent.pt"
    run = Run(path.with_suffix(".ckpt"), asdict(cfg), lr.agent, lr.opt, lr.gen, may_differ=("episodes",),
              unit="episode")
    run.extra = {"norm": lr.norm.state(), "clone": None}
    if run.resume():
        lr.norm.load(run.extra["norm"])
    if lr.envs.teacher is not None and run.extra["clone"] is None:
        # a run killed while cloning clones again: the same seed gives the same clone
        clone_teacher(lr, progress)
        run.extra["clone"] = {k: v.clone() for k, v in lr.agent.state_dict().items()}
        evaluate_and_checkpoint(run, lr, scn, {"episode": 0, "env_slots": 0, "wall_s": run.wall()})
    bar = tqdm(total=cfg.episodes, initial=run.done, desc=f"train {name}", unit="episode", file=sys.stderr,
               disable=not progress)
    while run.done < cfg.episodes:
        row = ppo_episode(lr, run.done)
        run.done += 1
        row["wall_s"] = run.wall()
        bar.update(1)
        bar.set_postfix(loss=f"{row['train_loss']:.3g}", bits_R=f"{row['train_bits_over_R']:.2f}")
        if run.done % cfg.eval_every == 0 or run.done == cfg.episodes:
            evaluate_and_checkpoint(run, lr, scn, row)
    bar.close()
    return ship(run, lr, scn, path, name, argv)


def ship(run: Run, lr: Learner, scn: Scenario, path: Path, name: str, argv: list[str] | None) -> dict:
    """Save the best held-out weights (gated per budget where there is a teacher) and the clone; card, curve."""
    cfg, envs = lr.cfg, lr.envs
    meta = {"format": FORMAT, "level": cfg.level, "scenario": scn.name, "n_sensors": scn.S, "teacher": envs.teacher,
            "n_features": n_features(cfg.level, scn.S, scn.n_x, envs.teacher is not None), "hidden": cfg.hidden,
            "codecs": cfg.codecs}
    shipped = run.shipped()
    gate = None
    if envs.teacher is not None:  # the shipped weights run only at the budgets where they beat the teacher
        lr.agent.load_state_dict(shipped)
        gate = gate_budgets(lr.agent.eval(), meta, scn, cfg.budgets, cfg.gate_episodes, horizon=envs.T)
    if run.extra["clone"] is not None:
        save_agent(path.with_name("clone.pt"), meta, run.extra["clone"])
    save_agent(path, meta if gate is None else {**meta, "gate": gate}, shipped)
    selected = run.best["at"] if run.best is not None else 0  # the best held-out evaluation (0: the clone)
    card = {"policy": name, "scenario": scn.name, "level": cfg.level, "codecs": envs.scheme, **provenance(argv),
            "seed": cfg.seed, "config": asdict(cfg), "parameters": sum(p.numel() for p in lr.agent.parameters()),
            "env_slots": cfg.episodes * envs.num_envs * envs.T,
            "wall_time_s": run.curve[-1]["wall_s"] if run.curve else None, "selected_episode": selected,
            "selected_heldout": _row(run.curve, selected)["heldout_by_budget"] if run.curve else None,
            "clone_heldout": _row(run.curve, 0)["heldout_by_budget"] if envs.teacher and run.curve else None,
            "heldout": {"seed": RATE_HELDOUT_SEED, "episodes_per_budget": cfg.eval_episodes,
                        "budgets": list(cfg.budgets), "selection": "least mean over budgets of log(level loss)"},
            "gate": None if gate is None else gate_card(gate, cfg.gate_episodes, GATE_SEED)}
    run.finish(path, card, _curve(f"{name} on {scn.name} ({envs.scheme} codecs)", eval_budget(cfg)))
    return card


def _row(curve: list[dict], episode: int) -> dict:
    return next((r for r in curve if r["episode"] == episode), curve[-1])


def _curve(title: str, budget: float) -> Curve:
    return Curve(title, (
        Panel("episode", "level loss per slot", (Line("episode", "train_loss", "training (sampled)"),
                                                 Line("episode", "heldout_loss", f"held-out, R = {budget:g} (mean rates)")),
              yscale="log"),
        Panel("episode", "bits per slot / R", (Line("episode", "train_bits_over_R", "training"),
                                               Line("episode", "heldout_bits_per_slot", "held-out", 1 / budget)))))
