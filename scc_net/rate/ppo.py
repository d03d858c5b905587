"""Recurrent PPO rate agent (paper Sec. III-D), CleanRL-style: read it top to bottom.

One agent per semantic level, conditioned on the budget R so that it serves every
budget. Actor and critic share a GRU (256); the actor's head is a factorized
categorical over sensors (7 rates each), the critic's a scalar. Rollouts of
`num_steps` slots from `num_envs` episodes of `RateVectorEnv`; GAE(γ, λ); clipped
surrogate; the old policy (the log-probabilities the ratio ρ_t is taken against)
is refreshed from the current weights every `e_update` epochs.

`init="greedy"` (the default) starts from the level's model-based allocator instead of
from nothing, `init="equal"` from equal allocation (the best classical answer for L1's
reconstruction error): the agent also sees that teacher's proposal (one-hot; it adds to the
logits with a learned gain κ), its actor is first trained by behaviour cloning on the
teacher's actions and its critic on their returns, and only then does PPO fine-tune it.
The clone is saved as clone.pt and is a candidate for the shipped weights like every
evaluation after it, so training can only improve on it (on the held-out episodes). The
shipped weights are then gated per budget (`gate_budgets`): deployed where they beat the
teacher on episodes of the gate's own by more than 2 SEM, the teacher bit for bit elsewhere.
`init="none"` is the paper's recipe.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from scc_net.rate.envs import RateVectorEnv, features, level_scheme, n_features
from scc_net.rate.gate import GATE_SEED, GATE_SEMS, paired_gate
from scc_net.codecs.models import DEFAULT_MODELS, read, torch_file
from scc_net.core.policy import PolicyObs, RatePolicy
from scc_net.rate.policies import TEACHERS, BudgetGuard, diffuse, make_teacher
from scc_net.core.provenance import git_state
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.core.scenario import load as load_scenario

FORMAT = "scc-net-rate/1"
BUDGETS = (2.0, 4.0, 8.0, 12.0, 16.0)
HELDOUT_SEED = 2**31 - 3
EVAL_BUDGET = 4.0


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
    gate_episodes: int = 64  # per budget, for the deployed agent's gate (`gate_budgets`)


INITS = (*TEACHERS, "none")


class Agent(nn.Module):
    """U_l,t → Linear-tanh → GRU(256) → (logits (S, 7), value).

    `aided`: the last S·7 inputs are a teacher's proposal, one-hot, which also adds to the logits
    with gain κ, so the agent can copy the teacher exactly and learns where to depart from it.
    """

    def __init__(self, n_in: int, n_sensors: int, hidden: int = 256, aided: bool = False, kappa0: float = 0.0):
        super().__init__()
        self.S, self.aided = n_sensors, aided
        if aided:
            self.kappa = nn.Parameter(torch.tensor(float(kappa0)))
        self.embed = nn.Sequential(nn.Linear(n_in, 128), nn.Tanh())
        self.gru = nn.GRU(128, hidden)
        self.actor = nn.Linear(hidden, n_sensors * (MAX_BITS + 1))
        self.critic = nn.Linear(hidden, 1)
        nn.init.orthogonal_(self.actor.weight, 0.01), nn.init.zeros_(self.actor.bias)
        nn.init.orthogonal_(self.critic.weight, 1.0), nn.init.zeros_(self.critic.bias)

    def forward(self, obs: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs (T, B, F), h (1, B, H) -> logits (T, B, S, 7), value (T, B), h."""
        z, h = self.gru(self.embed(obs), h)
        logits = self.actor(z).unflatten(-1, (self.S, MAX_BITS + 1))
        if self.aided:
            logits = logits + self.kappa * obs[..., -self.S * (MAX_BITS + 1):].unflatten(-1, (self.S, MAX_BITS + 1))
        return logits, self.critic(z).squeeze(-1), h

    def init_hidden(self, batch: int) -> torch.Tensor:
        return torch.zeros(1, batch, self.gru.hidden_size)


def dist(logits: torch.Tensor) -> torch.distributions.Categorical:
    return torch.distributions.Categorical(logits=logits)  # one categorical per sensor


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


class PPOPolicy(RatePolicy):
    """A trained agent as a `RatePolicy` (sim and the rate_agent service), deterministic and guarded.

    The agent's policy is stochastic; sampling it would make an episode's grants depend on what
    else shares its batch. Instead each sensor realises the policy's *mean* rate E_π[r_t^s]
    with an error-diffusion counter (as `equal` does with R/S), so the long-run bits per sensor
    are the policy's own. The most likely rate (argmax) is no substitute: a spread-out policy's
    mode is often 0 bits. The counters start at one half, so that a sharp policy's rate is
    rounded, not floored. `sharp_mode` (a what-if, `bench/deploy_rule.py`) realises the mode instead
    wherever it holds at least half the probability.

    `gate` (a cloned agent's, from its card: `gate_budgets`) lists the budgets where the agent's grants
    are deployed; at every other budget, measured or not, the policy grants its teacher's proposal, which
    is the teacher's own allocation bit for bit. None: the agent everywhere (training's evaluations).
    """

    sharp_mode = False

    def __init__(self, agent: Agent, level: str, budget: float | torch.Tensor, horizon: int, scn: Scenario,
                 teacher_name: str | None = None, codecs: list | None = None, gate: list[float] | None = None):
        self.agent, self.level, self.R, self.T = agent, level, torch.as_tensor(budget, dtype=torch.float64), horizon
        self.n_z = torch.tensor([s.n_z for s in scn.sensors])
        self.levels = torch.arange(MAX_BITS + 1, dtype=torch.float64)
        self.teacher = make_teacher(teacher_name, level, scn, self.R, horizon, codecs) if teacher_name else None
        if gate is not None and self.teacher is None:
            raise ValueError("gate: only an agent with a teacher (--init greedy|equal) has one")
        self.on = None if gate is None else torch.isin(self.R.reshape(-1), torch.tensor(gate, dtype=torch.float64))

    def init_state(self, batch):
        taught = self.teacher.init_state(batch) if self.teacher is not None else None
        return self.agent.init_hidden(batch), torch.full((batch, len(self.n_z)), 0.5, dtype=torch.float64), taught

    def act(self, obs: PolicyObs, state):
        h, acc, taught = state
        proposal = None
        if self.teacher is not None:
            proposal, taught = self.teacher.act(obs, taught)
        if self.on is not None and not bool(self.on.any()):
            return proposal, (h, acc, taught)  # gated off everywhere: the teacher, without running the agent
        with torch.no_grad():
            logits, _, h = self.agent(features(self.level, obs, self.R, self.T, proposal).unsqueeze(0), h)
        p = torch.softmax(logits[0].double(), -1)
        mean = (p * self.levels).sum(-1)  # (B, S) E_π[r]
        if self.sharp_mode:
            p_max, mode = p.max(-1)
            mean = torch.where(p_max >= 0.5, mode.to(mean.dtype), mean)
        r, nxt = diffuse(acc, mean)
        r = BudgetGuard.cap(r, obs.V, self.R, self.T, self.n_z)
        if self.on is not None:
            r = torch.where(self.on.unsqueeze(-1), r, proposal.to(r.dtype))
        return r, (h, nxt, taught)


def agent_name(level: str, codecs: str, init: str) -> str:
    """ppo-l3 (over the level's own codecs), ppo-l3-dpcm (over dpcm); -scratch: the paper's init, no cloning."""
    name = ("ppo-scratch-" if init == "none" else "ppo-") + level.lower()
    return name if codecs == "level" else f"{name}-{codecs.replace(':', '_').replace('.', '_')}"


def is_agent(policy: str) -> bool:
    """A trained agent's name: ppo-… (agent.pt), or bc-… (the same run's clone of its teacher, clone.pt)."""
    return policy.startswith(("ppo-", "bc-"))


def agent_path(models: Path | str | None, scn_name: str, policy: str) -> Path:
    if policy.startswith("bc-"):
        return Path(models or DEFAULT_MODELS) / scn_name / f"ppo-{policy[3:]}" / "clone.pt"
    return Path(models or DEFAULT_MODELS) / scn_name / policy / "agent.pt"


def load_agent(path: Path, scn: Scenario | None = None) -> tuple[Agent, dict]:
    blob, meta = read(path, FORMAT, "rate agent", "scc-net train rate")
    if scn is not None and meta["n_sensors"] != scn.S:
        raise ValueError(f"{path}: trained for n_sensors = {meta['n_sensors']}, scenario {scn.name!r} has {scn.S}")
    agent = Agent(meta["n_features"], meta["n_sensors"], meta["hidden"], aided=meta.get("teacher") is not None)
    agent.load_state_dict(blob["state_dict"])
    agent.eval().requires_grad_(False)
    return agent, meta


def load_policy(name: str, scn: Scenario, budget: float, models: Path | str | None = None,
                horizon: int | None = None, codecs: list | None = None) -> PPOPolicy:
    """A shipped agent; its teacher (if any) scores bits with `codecs`' own model where they have one."""
    agent, meta = load_agent(agent_path(models, scn.name, name), scn)
    gate = meta.get("gate")
    on = None if gate is None else [float(b) for b, g in gate.items() if g["on"]]
    return PPOPolicy(agent, meta["level"], budget, horizon or scn.slots, scn, meta.get("teacher"), codecs, on)


def evaluate(agent: Agent, cfg: PPOConfig, scn: Scenario, budgets: tuple[float, ...] | None = None
             ) -> dict[float, dict[str, float]]:
    """Held-out episodes, `eval_episodes` per budget and every budget in one batch, through `sim.evaluate`,
    the harness every evaluation uses."""
    from scc_net.codecs.schemes import codecs_for
    from scc_net.core.sim import System
    from scc_net.core.sim import evaluate as run_heldout

    budgets = tuple(budgets or cfg.budgets)
    T, n = cfg.horizon or scn.slots, cfg.eval_episodes
    R = torch.tensor(budgets, dtype=torch.float64).repeat_interleave(n)
    sys_ = System(scn, codecs_for(level_scheme(cfg.level, cfg.codecs), scn), budget=R)
    pol = PPOPolicy(agent, cfg.level, R, T, scn, teacher_of(cfg), sys_.codecs)
    ro = run_heldout(sys_, pol, len(R), HELDOUT_SEED, T)
    loss = level_loss(ro, cfg.level)
    bits = ro.bits.sum(-1)
    out = {}
    for i, b in enumerate(budgets):
        k = slice(i * n, (i + 1) * n)
        out[b] = {"loss": float(loss[k].mean()), "lqr_cost": float(ro.cost[k].mean()), "est_mse": float(ro.est[k].mean()),
                  "rec_mse": float(ro.rec[k].mean()), "bits_per_slot": float(bits[k].mean())}
    return out


def level_loss(ro, level: str) -> torch.Tensor:
    """Per-episode loss of a level (E,): L1 rec_mse (mean over sensors), L2 est_mse, L3 LQR cost."""
    return {"L1": ro.rec.mean(-1), "L2": ro.est, "L3": ro.cost}[level]


def gate_budgets(agent: Agent, meta: dict, scn: Scenario, budgets: tuple[float, ...], episodes: int,
                 seed: int = GATE_SEED, horizon: int | None = None) -> dict[str, dict]:
    """Where a cloned agent is deployed (`PPOPolicy.gate`): at each budget, `episodes` episodes of `seed` run
    once with the teacher and once with the agent on the same noise; the agent is on at that budget only
    for a paired gain in its level's loss above 2 SEM (`gate.paired_gate`, the codecs' rule), else the
    teacher runs there bit for bit. The seed is not the selection's, so the checkpoint chosen on those
    episodes is not also judged on them. Returns, per budget, both mean losses, the gain, its SEM, the decision."""
    from scc_net.codecs.schemes import codecs_for
    from scc_net.core.sim import System
    from scc_net.core.sim import evaluate as run_heldout

    if meta.get("teacher") is None:
        raise ValueError("gate: the agent has no teacher (trained with --init none); there is nothing to gate to")
    T = horizon or scn.slots
    R = torch.tensor(budgets, dtype=torch.float64).repeat_interleave(episodes)
    sys_ = System(scn, codecs_for(level_scheme(meta["level"], meta["codecs"]), scn), budget=R)
    teacher = make_teacher(meta["teacher"], meta["level"], scn, R, T, sys_.codecs)
    agent_pol = PPOPolicy(agent, meta["level"], R, T, scn, meta["teacher"], sys_.codecs)
    loss = {who: level_loss(run_heldout(sys_, pol, len(R), seed, T), meta["level"])
            for who, pol in (("teacher", teacher), ("agent", agent_pol))}
    out = {}
    for i, b in enumerate(budgets):
        k = slice(i * episodes, (i + 1) * episodes)
        out[f"{b:g}"] = {"teacher": float(loss["teacher"][k].mean()), "agent": float(loss["agent"][k].mean()),
                         **paired_gate(loss["teacher"][k], loss["agent"][k])}
    return out


def gate_card(gate: dict[str, dict], episodes: int, seed: int) -> dict:
    return {"budgets": gate, "episodes_per_budget": episodes, "seed": seed,
            "rule": f"the agent's grants at a budget iff its paired gain over the teacher > 0 and > {GATE_SEMS:g} SEM; "
                    "the teacher's at every other budget (ppo.gate_budgets)"}


def regate(path: Path, argv: list[str] | None = None, episodes: int = PPOConfig.gate_episodes,
           scn: Scenario | None = None) -> dict:
    """Gate a trained cloned agent (agent.pt) without retraining: the weights stay, its meta and card get the
    gate of `gate_budgets` over the card's training budgets; a card's earlier gate is kept under `regated`.
    `scn` overrides the preset the agent names (an agent of a scenario file)."""
    path = Path(path)
    blob, meta = read(path, FORMAT, "rate agent", "scc-net train rate")
    card_path = path.with_suffix(".json")
    card = json.loads(card_path.read_text()) if card_path.is_file() else {}
    budgets = tuple(float(b) for b in card.get("config", {}).get("budgets", BUDGETS))
    scn = scn or load_scenario(meta["scenario"])
    agent, _ = load_agent(path, scn)
    gate = gate_budgets(agent, meta, scn, budgets, episodes)
    _save_agent(path, {**meta, "gate": gate}, blob["state_dict"])
    commit, dirty = git_state()
    card["regated"] = {"command": "scc-net " + " ".join(argv or ["train", "regate", str(path)]),
                       "git_commit": commit, "git_dirty": dirty,
                       "gate_before": card.get("gate")}
    card["gate"] = gate_card(gate, episodes, GATE_SEED)
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return card


def _save_agent(path: Path, meta: dict, weights: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"meta": meta, "state_dict": weights}, tmp)
    tmp.replace(path)


def score(heldout: dict[float, dict[str, float]]) -> float:
    """What selects the shipped weights: the mean over budgets of log(level loss), so every budget counts alike."""
    return float(np.mean([np.log(max(v["loss"], 1e-12)) for v in heldout.values()]))


def gae(rew: torch.Tensor, val: torch.Tensor, next_value: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """GAE(γ, λ) advantages of one rollout (T, E): no episode ends inside it, truncation bootstraps."""
    adv = torch.zeros_like(rew)
    last = torch.zeros_like(next_value)
    for k in reversed(range(rew.shape[0])):
        nv = next_value if k == rew.shape[0] - 1 else val[k + 1]
        last = rew[k] + gamma * nv - val[k] + gamma * lam * last
        adv[k] = last
    return adv


BC_EPISODE0 = 10**6  # cloning draws its noise from episodes of its own, away from PPO's


def teacher_of(cfg: PPOConfig) -> str | None:
    return None if cfg.init == "none" else cfg.init


def clone_teacher(agent: Agent, envs: RateVectorEnv, norm: RunningStd, gen: torch.Generator, cfg: PPOConfig,
                  progress: bool) -> None:
    """Behaviour cloning: the teacher drives every environment for `bc_episodes`; the actor learns its rates
    (cross-entropy) and the critic the TD(λ) return of them, so PPO starts from the teacher with a critic that
    knows it."""
    E, T, S, ns = envs.num_envs, envs.T, envs.scn.S, cfg.num_steps
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.bc_lr, eps=1e-5)
    for ep in tqdm(range(cfg.bc_episodes), desc=f"clone {cfg.init}", unit="episode", file=sys.stderr, disable=not progress):
        obs, _ = envs.reset(seed=cfg.seed, options={"episode": BC_EPISODE0 + ep})
        h = agent.init_hidden(E)
        chunks = []
        for _ in range(T // ns):
            h0 = h.clone()
            b_obs = torch.zeros(ns, E, obs.shape[-1])
            b_act = torch.zeros(ns, E, S, dtype=torch.int64)
            b_val, b_rew = torch.zeros(ns, E), torch.zeros(ns, E)
            for k in range(ns):
                o = torch.as_tensor(obs)
                with torch.no_grad():
                    _, value, h = agent(o.unsqueeze(0), h)
                b_obs[k], b_act[k], b_val[k] = o, envs.proposal, value[0]
                obs, rew, *_ = envs.step(envs.proposal.numpy())
                b_rew[k] = torch.as_tensor(norm(rew), dtype=torch.float32)
            with torch.no_grad():
                next_value = agent(torch.as_tensor(obs).unsqueeze(0), h)[1][0]
            chunks.append((h0, b_obs, b_act, gae(b_rew, b_val, next_value, cfg.gamma, cfg.gae_lambda) + b_val))
        for _ in range(cfg.update_epochs):
            for i in torch.randperm(len(chunks), generator=gen).tolist():
                h0, b_obs, b_act, ret = chunks[i]
                for idx in torch.randperm(E, generator=gen).chunk(cfg.num_minibatches):
                    logits, value, _ = agent(b_obs[:, idx], h0[:, idx])
                    ce = -dist(logits).log_prob(b_act[:, idx]).sum(-1).mean()
                    loss = ce + cfg.vf_coef * 0.5 * ((value - ret[:, idx]) ** 2).mean()
                    opt.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
                    opt.step()


def eval_budget(cfg: PPOConfig) -> float:
    return EVAL_BUDGET if EVAL_BUDGET in cfg.budgets else cfg.budgets[0]


def train_rate(cfg: PPOConfig, out: Path, progress: bool = True, argv: list[str] | None = None,
               scn: Scenario | None = None) -> dict:
    """Train one agent; resumable from <out>/<scenario>/ppo-<level>/agent.ckpt. `scn` overrides cfg.scenario."""
    torch.manual_seed(cfg.seed)
    scn = scn or load_scenario(cfg.scenario)
    # No budget guard in training: the virtual-queue penalty is what teaches the agent the budget (paper);
    # the guard is a deployment safety net (`PPOPolicy`), so its trimming never decides the allocation.
    if cfg.init not in INITS:
        raise ValueError(f"init: expected one of {', '.join(INITS)}, got {cfg.init!r}")
    aided = teacher_of(cfg) is not None
    envs = RateVectorEnv(scn, cfg.level, cfg.num_envs, cfg.budgets, cfg.codecs, horizon=cfg.horizon, guard=False,
                         teacher=teacher_of(cfg))
    T, E, S = envs.T, cfg.num_envs, scn.S
    if T % cfg.num_steps:
        raise ValueError(f"num_steps: must divide the horizon T = {T}, got {cfg.num_steps}")
    agent = Agent(n_features(cfg.level, S, aided), S, cfg.hidden, aided, cfg.kappa0)
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.lr, eps=1e-5)
    gen = torch.Generator().manual_seed(cfg.seed)
    norm = RunningStd(cfg.gamma, E)
    name = agent_name(cfg.level, cfg.codecs, cfg.init)
    path = Path(out) / scn.name / name / "agent.pt"
    ckpt = path.with_suffix(".ckpt")
    path.parent.mkdir(parents=True, exist_ok=True)
    curve: list[dict] = []
    episode, wall0, clone = 0, 0.0, None
    best: dict = {"score": float("inf"), "episode": 0, "state_dict": None}  # the held-out best weights ship
    if ckpt.is_file():
        blob = torch_file(ckpt, "training checkpoint")
        same = {k: v for k, v in blob["config"].items() if k != "episodes"} == \
            {k: v for k, v in asdict(cfg).items() if k != "episodes"}  # a run may be lengthened or cut short
        if not same:
            raise ValueError(f"{ckpt}: a checkpoint of another configuration; delete it or use another --out")
        agent.load_state_dict(blob["model"]), opt.load_state_dict(blob["opt"]), gen.set_state(blob["gen"])
        norm.load(blob["norm"])
        episode, curve, wall0, best, clone = blob["episode"], blob["curve"], blob["wall"], blob["best"], blob["clone"]
    t_start = time.monotonic()

    def checkpoint(row: dict) -> None:
        """Held-out evaluation of the current weights (a candidate for shipping), then a resumable checkpoint."""
        nonlocal best
        agent.eval()
        heldout = evaluate(agent, cfg, scn)
        row.update({f"heldout_{k}": v for k, v in heldout[eval_budget(cfg)].items()}, heldout_score=score(heldout))
        row["heldout_by_budget"] = {f"{b:g}": v for b, v in heldout.items()}
        if row["heldout_score"] < best["score"]:
            best = {"score": row["heldout_score"], "episode": row["episode"],
                    "state_dict": {k: v.clone() for k, v in agent.state_dict().items()}}
        agent.train()
        curve.append(row)
        torch.save({"config": asdict(cfg), "model": agent.state_dict(), "opt": opt.state_dict(),
                    "gen": gen.get_state(), "norm": norm.state(), "episode": episode, "curve": curve,
                    "wall": row["wall_s"], "best": best, "clone": clone}, ckpt)

    if aided and clone is None:  # a run killed while cloning clones again: the same seed gives the same clone
        clone_teacher(agent, envs, norm, gen, cfg, progress)
        clone = {k: v.clone() for k, v in agent.state_dict().items()}
        checkpoint({"episode": 0, "env_slots": 0, "wall_s": wall0 + time.monotonic() - t_start})
    bar = tqdm(total=cfg.episodes, initial=episode, desc=f"train {name}", unit="episode", file=sys.stderr,
               disable=not progress)
    mb_envs = E // cfg.num_minibatches
    while episode < cfg.episodes:
        if cfg.anneal_lr:
            opt.param_groups[0]["lr"] = cfg.lr * (1.0 - episode / cfg.episodes)
        # Training episode e draws the same noise whether the run was resumed or not.
        obs, _ = envs.reset(seed=cfg.seed, options={"episode": episode})
        h = agent.init_hidden(E)
        ep_loss, ep_bits, ep_ret = [], [], 0.0
        for _ in range(T // cfg.num_steps):
            # ---- rollout: num_steps slots of every environment ----
            h0 = h.clone()
            b_obs = torch.zeros(cfg.num_steps, E, obs.shape[-1])
            b_act = torch.zeros(cfg.num_steps, E, S, dtype=torch.int64)
            b_logp, b_val, b_rew = (torch.zeros(cfg.num_steps, E) for _ in range(3))
            for k in range(cfg.num_steps):
                o = torch.as_tensor(obs)
                with torch.no_grad():
                    logits, value, h = agent(o.unsqueeze(0), h)
                d = dist(logits[0])
                a = torch.multinomial(d.probs.reshape(-1, MAX_BITS + 1), 1, generator=gen).reshape(E, S)
                obs, rew, _, trunc, info = envs.step(a.numpy())
                b_obs[k], b_act[k], b_val[k] = o, a, value[0]
                b_logp[k] = d.log_prob(a).sum(-1)
                b_rew[k] = torch.as_tensor(norm(rew), dtype=torch.float32)
                ep_ret += float(rew.mean())
                ep_loss.append(info["loss"].mean()), ep_bits.append((info["bits"].sum(-1) / envs.R.numpy()).mean())
            with torch.no_grad():  # bootstrap from the next (or, at truncation, the final) observation
                next_value = agent(torch.as_tensor(obs).unsqueeze(0), h)[1][0]
            adv = gae(b_rew, b_val, next_value, cfg.gamma, cfg.gae_lambda)
            ret = adv + b_val
            # ---- update: minibatches of whole environment sequences, GRU re-run from h0 ----
            old_logp = b_logp.clone()
            for epoch in range(cfg.update_epochs):
                if epoch and epoch % cfg.e_update == 0:  # θ_old ← θ
                    with torch.no_grad():
                        old_logp = dist(agent(b_obs, h0)[0]).log_prob(b_act).sum(-1)
                perm = torch.randperm(E, generator=gen)
                for i in range(cfg.num_minibatches):
                    idx = perm[i * mb_envs:(i + 1) * mb_envs]
                    logits, value, _ = agent(b_obs[:, idx], h0[:, idx])
                    d = dist(logits)
                    logp = d.log_prob(b_act[:, idx]).sum(-1)
                    ratio = (logp - old_logp[:, idx]).exp()
                    mb_adv = adv[:, idx]
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                    pg = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
                    v_loss = 0.5 * ((value - ret[:, idx]) ** 2).mean()
                    entropy = d.entropy().sum(-1).mean()
                    loss = pg - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
                    opt.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
                    opt.step()
            h = h.detach()
        episode += 1
        bar.update(1)
        row = {"episode": episode, "env_slots": episode * E * T, "train_return": ep_ret, "train_loss": float(np.mean(ep_loss)),
               "train_bits_over_R": float(np.mean(ep_bits)), "wall_s": wall0 + time.monotonic() - t_start}
        bar.set_postfix(loss=f"{row['train_loss']:.3g}", bits_R=f"{row['train_bits_over_R']:.2f}")
        if episode % cfg.eval_every == 0 or episode == cfg.episodes:
            checkpoint(row)
    bar.close()
    meta = {"format": FORMAT, "level": cfg.level, "scenario": scn.name, "n_sensors": S, "teacher": teacher_of(cfg),
            "n_features": n_features(cfg.level, S, aided), "hidden": cfg.hidden, "codecs": cfg.codecs}
    shipped = best["state_dict"] or agent.state_dict()
    gate = None
    if aided:  # the shipped weights run only at the budgets where they beat the teacher (`gate_budgets`)
        agent.load_state_dict(shipped)
        gate = gate_budgets(agent.eval(), meta, scn, cfg.budgets, cfg.gate_episodes, horizon=T)
    if clone is not None:
        _save_agent(path.with_name("clone.pt"), meta, clone)
    _save_agent(path, meta if gate is None else {**meta, "gate": gate}, shipped)
    commit, dirty = git_state()
    card = {"policy": name, "scenario": scn.name, "level": cfg.level, "codecs": envs.scheme,
            "command": "scc-net train rate " + " ".join(argv or []), "seed": cfg.seed,
            "git_commit": commit, "git_dirty": dirty,
            "config": asdict(cfg), "parameters": sum(p.numel() for p in agent.parameters()),
            "env_slots": cfg.episodes * E * T, "wall_time_s": curve[-1]["wall_s"] if curve else None,
            "selected_episode": best["episode"],  # the shipped weights: the best held-out evaluation (0: the clone)
            "selected_heldout": _row(curve, best["episode"])["heldout_by_budget"] if curve else None,
            "clone_heldout": _row(curve, 0)["heldout_by_budget"] if aided and curve else None,
            "heldout": {"seed": HELDOUT_SEED, "episodes_per_budget": cfg.eval_episodes, "budgets": list(cfg.budgets),
                        "selection": "least mean over budgets of log(level loss)"},
            "gate": None if gate is None else gate_card(gate, cfg.gate_episodes, GATE_SEED)}
    path.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    _write_curve(path.with_suffix(".curve.csv"), curve, f"{name} on {scn.name} ({envs.scheme} codecs)",
                 eval_budget(cfg))
    ckpt.unlink(missing_ok=True)
    return card


def add_train_rate_parser(sub) -> None:
    d = PPOConfig()
    p = sub.add_parser("rate", help="train a PPO rate agent for one semantic level", description=(
        "Train the recurrent PPO rate agent of one level on the batched rate-allocation environment "
        "(scc_net.rate.envs): reward -(L_l + beta V_t sum_s R_t^s), beta 0.05/0.01/0.03 for L1/L2/L3. One agent "
        "serves every budget: each training episode draws R from --budget. With --init greedy (the default) "
        "or equal the agent also sees that classical allocator's proposal and is first trained to copy it "
        "(behaviour cloning, critic included), so PPO starts where the allocator is. Prints a progress bar, evaluates on held-out "
        "episodes at every budget every --eval-every episodes (the clone too), ships the weights with the best "
        "held-out score, and writes <out>/<scenario>/ppo-<level>[-<codecs>]/agent.pt (and clone.pt) with a JSON "
        "card and a training-curve CSV and PNG; a checkpoint (agent.ckpt) at every evaluation makes an "
        "interrupted run resume where it stopped when started again with the same arguments."))
    p.add_argument("--scenario", default=d.scenario, metavar="NAME|FILE", help="(default: %(default)s)")
    p.add_argument("--level", choices=("L1", "L2", "L3"), default=d.level, help="semantic level (default: %(default)s)")
    p.add_argument("--budget", default=",".join(f"{b:g}" for b in d.budgets), metavar="R[,R...]",
                   help="budget(s) in bits per slot over all sensors, drawn per episode (default: %(default)s)")
    p.add_argument("--codecs", default=d.codecs, metavar="level|SCHEME",
                   help="frozen codecs: `level` = the level's Kalman-aided GRU-AE (kgru-l*) from models/, the "
                        "paper's pairing with codecs that hold the loop, or a scheme such as dpcm (default: "
                        "%(default)s; the agent is then named ppo-<level>, else ppo-<level>-<scheme>)")
    p.add_argument("--init", choices=INITS, default=d.init,
                   help="greedy: clone the level's greedy allocator before PPO; equal: clone equal allocation (the "
                        "best classical answer for L1); none: the paper's random start (name gets -scratch) "
                        "(default: %(default)s)")
    p.add_argument("--bc-episodes", type=int, default=d.bc_episodes, metavar="N",
                   help="cloning episodes of every environment (default: %(default)s)")
    p.add_argument("--bc-lr", type=float, default=d.bc_lr, help="cloning's learning rate (default: %(default)s)")
    p.add_argument("--lr", type=float, default=d.lr, help="PPO's learning rate (default: %(default)s)")
    p.add_argument("--ent-coef", type=float, default=d.ent_coef, help="entropy bonus (default: %(default)s)")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, metavar="N",
                   help="held-out episodes per budget at each evaluation (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.episodes * d.num_envs * 500, metavar="N",
                   help="environment slots in all, rounded up to whole episodes of every environment "
                        "(default: %(default)s)")
    p.add_argument("--envs", type=int, default=d.num_envs, help="parallel environments (default: %(default)s)")
    p.add_argument("--eval-every", type=int, default=d.eval_every, metavar="N",
                   help="held-out evaluation + checkpoint period, in episodes (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="training seed (default: %(default)s)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="models folder (default: the shipped models/)")
    p.add_argument("--no-progress", action="store_true")


def cmd_train_rate(args, argv: list[str]) -> int:
    try:
        budgets = tuple(float(b) for b in str(args.budget).split(","))
    except ValueError:
        raise ValueError(f"--budget: expected numbers separated by commas, got {args.budget!r}") from None
    if args.steps < 1 or args.envs < cfg_min_envs():
        raise ValueError(f"--steps and --envs: expected positive integers (--envs >= {cfg_min_envs()})")
    if args.bc_episodes < 1 or args.eval_episodes < 1 or not (args.lr > 0 and args.bc_lr > 0) or not args.ent_coef >= 0:
        raise ValueError("--bc-episodes, --eval-episodes: expected positive integers; --lr, --bc-lr > 0; "
                         "--ent-coef >= 0")
    torch.set_num_threads(1)  # small nets, many small ops: threads cost more than they give
    scn = load_scenario(args.scenario)
    per_episode = args.envs * scn.slots
    cfg = PPOConfig(scenario=args.scenario, level=args.level, codecs=args.codecs, budgets=budgets,
                    episodes=-(-args.steps // per_episode), seed=args.seed, num_envs=args.envs,
                    eval_every=args.eval_every, init=args.init, bc_episodes=args.bc_episodes, bc_lr=args.bc_lr, lr=args.lr,
                    ent_coef=args.ent_coef, eval_episodes=args.eval_episodes)
    card = train_rate(cfg, args.out or DEFAULT_MODELS, progress=not args.no_progress, argv=argv[2:])
    print(json.dumps({k: card[k] for k in ("policy", "scenario", "codecs", "env_slots", "wall_time_s",
                                           "parameters", "selected_episode", "selected_heldout")}))
    return 0


def cfg_min_envs() -> int:
    return PPOConfig().num_minibatches


def _row(curve: list[dict], episode: int) -> dict:
    return next((r for r in curve if r["episode"] == episode), curve[-1])


def _write_curve(path: Path, curve: list[dict], title: str, budget: float) -> None:
    if not curve:
        return
    keys = [k for k in curve[-1] if k != "heldout_by_budget"]
    lines = [",".join(keys)] + [",".join(str(r.get(k, "")) for k in keys) for r in curve]
    path.write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ep = [r["episode"] for r in curve]
    tr = [r for r in curve if "train_loss" in r]  # the clone's row (episode 0) has no training episode
    ax[0].plot([r["episode"] for r in tr], [r["train_loss"] for r in tr], label="training (sampled)")
    ax[0].plot(ep, [r["heldout_loss"] for r in curve], label=f"held-out, R = {budget:g} (mean rates)")
    ax[0].set(xlabel="episode", ylabel="level loss per slot", yscale="log")
    ax[0].legend()
    ax[1].plot([r["episode"] for r in tr], [r["train_bits_over_R"] for r in tr], label="training")
    ax[1].plot(ep, [r["heldout_bits_per_slot"] / budget for r in curve], label="held-out")
    ax[1].set(xlabel="episode", ylabel="bits per slot / R")
    ax[1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(str(path)[: -len(".csv")] + ".png", dpi=110)
    plt.close(fig)
