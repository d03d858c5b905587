"""A trained rate agent: the network, the policy it deploys as, and its checkpoint.

The network (paper Sec. III-D) is one recurrent actor-critic per semantic level, conditioned on the
budget R so that it serves every budget; `ppo` trains it. Checkpoints live at
<models>/<scenario>/<name>/agent.pt (the shipped weights) and clone.pt (a cloned run's clone of its
teacher, before PPO), with the card agent.json beside them.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import nn

from scc_net.codecs.models import DEFAULT_MODELS, read
from scc_net.codecs.schemes import codecs_for
from scc_net.core.policy import PolicyObs, RatePolicy
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.core.sim import System
from scc_net.core.torchfile import save_atomic
from scc_net.rate.envs import features, state_scale
from scc_net.rate.policies import BudgetGuard, diffuse, make_teacher
from scc_net.rate.registry import level_scheme

FORMAT = "scc-net-rate/1"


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


class PPOPolicy(RatePolicy):
    """A trained agent as a `RatePolicy` (sim and the rate_agent service), deterministic and guarded.

    The agent's policy is stochastic; sampling it would make an episode's grants depend on what
    else shares its batch. Instead each sensor realises the policy's *mean* rate E_π[r_t^s]
    with an error-diffusion counter (as `equal` does with R/S), so the long-run bits per sensor
    are the policy's own. The most likely rate (argmax) is no substitute: a spread-out policy's
    mode is often 0 bits. The counters start at one half, so that a sharp policy's rate is
    rounded, not floored. `sharp_mode` (a what-if, `bench/deploy_rule.py`) realises the mode instead
    wherever it holds at least half the probability.

    `gate` (a cloned agent's, from its meta: `gate_agent.gate_budgets`) lists the budgets where the agent's grants
    are deployed; at every other budget, measured or not, the policy grants its teacher's proposal, which
    is the teacher's own allocation bit for bit. None: the agent everywhere (training's evaluations).
    """

    sharp_mode = False

    def __init__(self, agent: Agent, level: str, budget: float | torch.Tensor, horizon: int, scn: Scenario,
                 teacher_name: str | None = None, codecs: list | None = None, gate: list[float] | None = None):
        self.agent, self.level, self.R, self.T = agent, level, torch.as_tensor(budget, dtype=torch.float64), horizon
        self.scale = state_scale(scn)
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
            logits, _, h = self.agent(features(self.level, obs, self.R, self.T, proposal, self.scale).unsqueeze(0), h)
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


def agent_path(models: Path | str | None, scn_name: str, policy: str) -> Path:
    """ppo-… is <name>/agent.pt; bc-… the clone.pt of the same run (ppo-…)."""
    if policy.startswith("bc-"):
        return Path(models or DEFAULT_MODELS) / scn_name / f"ppo-{policy[3:]}" / "clone.pt"
    return Path(models or DEFAULT_MODELS) / scn_name / policy / "agent.pt"


def load_agent(path: Path, scn: Scenario | None = None) -> tuple[Agent, dict]:
    blob, meta = read(path, FORMAT, "rate agent", "scc-net train rate")
    if scn is not None and meta["n_sensors"] != scn.S:
        raise ValueError(f"{path}: trained for n_sensors = {meta['n_sensors']}, scenario {scn.name!r} has {scn.S}")
    # the paper-recipe agents' meta names no teacher
    agent = Agent(meta["n_features"], meta["n_sensors"], meta["hidden"], aided=meta.get("teacher") is not None)
    agent.load_state_dict(blob["state_dict"])
    agent.eval().requires_grad_(False)
    return agent, meta


def save_agent(path: Path, meta: dict, weights: dict) -> None:
    save_atomic(path, {"meta": meta, "state_dict": weights})


def load_policy(name: str, scn: Scenario, budget: float, models: Path | str | None = None,
                horizon: int | None = None, codecs: list | None = None) -> PPOPolicy:
    """A shipped agent; its teacher (if any) scores bits with `codecs`' own model where they have one."""
    agent, meta = load_agent(agent_path(models, scn.name, name), scn)
    gate = meta.get("gate")
    on = None if gate is None else [float(b) for b, g in gate.items() if g["on"]]
    return PPOPolicy(agent, meta["level"], budget, horizon or scn.slots, scn, meta.get("teacher"), codecs, on)


def at_budgets(scn: Scenario, level: str, codecs: str, budgets: Sequence[float], episodes: int
               ) -> tuple[System, torch.Tensor]:
    """An agent's closed loop at every budget in one batch, `episodes` episodes each in turn: (system, R (E,))."""
    R = torch.tensor(tuple(budgets), dtype=torch.float64).repeat_interleave(episodes)
    return System(scn, codecs_for(level_scheme(level, codecs), scn), budget=R), R


def per_budget(x: torch.Tensor, budgets: Sequence[float], episodes: int) -> list[tuple[float, torch.Tensor]]:
    """(R, its episodes' entries) of a per-episode tensor of an `at_budgets` batch."""
    return [(b, x[i * episodes:(i + 1) * episodes]) for i, b in enumerate(budgets)]
