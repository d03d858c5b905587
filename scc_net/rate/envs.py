"""The rate-allocation problem as a gymnasium environment, on the batched simulator.

`RateVectorEnv` steps all `num_envs` episodes in one `sim.step` call (one tensor
op per stage, not a loop of environments); `RateEnv` is the same problem as a
single `gymnasium.Env` (what gymnasium's checker and `SyncVectorEnv` take).

  observation  U_l,t (float32): W_t^1:S as bad-state flags, V_t; + log diag Σ_t-1|t-1 and
               x̂_t-1 for L2; + x_des,t for L3 (paper, Sec. III-D). Added to the paper's:
               R (so one agent serves every budget) and t/T (the budget is per episode).
  action       r_t^s ∈ {0..6} per sensor, i.e. R_t^s ∈ {0, N_z, …, 6 N_z} bits
  reward       −(L_l,t + β_l V_t Σ_s R_t^s),  β = 0.05 / 0.01 / 0.03 for L1 / L2 / L3
  episodes     end by truncation at the horizon T; all environments end together.
  teacher      (option) + a classical allocator's proposal for this slot, one-hot per sensor
               (the level's greedy allocator, or equal): the agent then starts from it by
               behaviour cloning and learns what to change (`ppo`, --init).

The frozen codecs are the chosen level's Kalman-aided ones (`kgru-l1` … from `models/`)
unless `codecs` names another scheme, e.g. `dpcm`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from scc_net.codecs.schemes import codecs_for
from scc_net.core import sim
from scc_net.core.levels import check_level, slot_loss
from scc_net.core.policy import PolicyObs
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.core.scenario import load as load_scenario
from scc_net.rate.policies import BETA, BudgetGuard, make_teacher
from scc_net.rate.registry import level_scheme

POS_SCALE = 50.0  # m: the vehicles travel about 50 m in a 500-slot paper episode


def n_features(level: str, S: int, n_x: int, aided: bool = False) -> int:
    per_state = {"L1": 0, "L2": 2, "L3": 3}[check_level(level)]  # L2: log Σ's diagonal and x̂; L3: also x_des
    return S + 3 + per_state * n_x + (S * (MAX_BITS + 1) if aided else 0)


def state_scale(scn: Scenario) -> torch.Tensor:
    """(n_x,) what each state is divided by in the features: a planar object's position by 50 m, every other
    state (velocities in m/s, a pole's angle) by 1, so that every entry is O(1)."""
    parts = [torch.tensor([POS_SCALE, POS_SCALE] + [1.0] * (o.n - 2)) if o.planar else torch.ones(o.n)
             for o in scn.objects]
    return torch.cat(parts).to(torch.float64)


def features(level: str, obs: PolicyObs, budget: torch.Tensor, horizon: int,
             proposal: torch.Tensor | None = None, scale: torch.Tensor | None = None) -> torch.Tensor:
    """U_l,t as one float32 vector per episode (B, n_features); `proposal` (B, S): a teacher's rates, one-hot last."""
    B = obs.V.shape[0]
    parts = [obs.bad.to(torch.float64), (obs.V / 16.0).clamp(-10, 10).unsqueeze(-1),
             (budget / 16.0).expand(B).unsqueeze(-1), torch.full((B, 1), obs.t / horizon, dtype=torch.float64)]
    if level in ("L2", "L3"):
        diag = torch.diagonal(obs.P_post, dim1=-2, dim2=-1)
        parts += [torch.log(diag.clamp_min(1e-12)) / 10.0, obs.x_post / scale]
    if level == "L3":
        parts.append(obs.x_des / scale)
    if proposal is not None:
        parts.append(torch.nn.functional.one_hot(proposal, MAX_BITS + 1).flatten(-2).to(torch.float64))
    return torch.cat(parts, -1).to(torch.float32)


class RateVectorEnv(VectorEnv):
    """num_envs episodes of the closed loop; the agent picks every sensor's rate each slot."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, scenario: str | Scenario = "paper-multi", level: str = "L3", num_envs: int = 64,
                 budget: float | Sequence[float] = 4.0, codecs: str = "level",
                 models: Path | str | None = None, horizon: int | None = None, guard: bool = True,
                 teacher: str | None = None):
        self.scn = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.level = check_level(level)
        self.beta = BETA[level]
        self.num_envs = num_envs
        self.budgets = np.atleast_1d(np.asarray(budget, dtype=np.float64))
        limit = MAX_BITS * sum(s.n_z for s in self.scn.sensors)
        if (self.budgets <= 0).any() or (self.budgets > limit).any():
            raise ValueError(f"budget: expected 0 < R <= {limit} bits per slot, got {budget}")
        self.scheme = level_scheme(level, codecs)
        self.sys = sim.System(self.scn, codecs_for(self.scheme, self.scn, models), budget=0.0)
        self.T = horizon or self.scn.slots
        self.n_z = torch.tensor([s.n_z for s in self.scn.sensors])
        self.guard = guard
        # The teacher's proposal (E, S): an observation feature, and the target of behaviour cloning.
        self.teacher = teacher
        self.proposal: torch.Tensor | None = None
        self.delays = np.array(self.sys.delays)
        S = self.scn.S
        self.scale = state_scale(self.scn)
        n_in = n_features(level, S, self.scn.n_x, teacher is not None)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (n_in,), np.float32)
        self.single_action_space = gym.spaces.MultiDiscrete(np.full(S, MAX_BITS + 1))
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._seed, self._episode, self._done = 0, 0, False

    def _start(self) -> np.ndarray:
        E, first = self.num_envs, self._episode * self.num_envs
        self.tapes = draw_tapes(self.scn, self._seed, E, self.T, first_episode=first)
        pick = np.random.default_rng([self._seed, self._episode]).integers(len(self.budgets), size=E)
        self.R = torch.as_tensor(self.budgets[pick])
        self.sys.budget = self.R  # the virtual queue runs against each episode's own R
        if self.teacher is not None:
            self._teacher = make_teacher(self.teacher, self.level, self.scn, self.R, self.T, self.sys.codecs)
            self._teacher_state = self._teacher.init_state(E)
        self.state = sim.reset(self.sys, torch.as_tensor(self.tapes.x0, dtype=sim.DTYPE))
        self._done = False
        return self._obs()

    def _obs(self) -> np.ndarray:
        bad = torch.as_tensor(self.tapes.bad[:, min(self.state.t, self.T - 1)])
        obs = sim.observation(self.state, bad)
        if self.teacher is not None:
            self.proposal, self._teacher_state = self._teacher.act(obs, self._teacher_state)
        return features(self.level, obs, self.R, self.T, self.proposal, self.scale).numpy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """options={"episode": e} starts at training episode e of this seed (a resumed run)."""
        if seed is not None:
            self._seed, self._episode = seed, 0
        else:
            self._episode += 1
        if options and "episode" in options:
            self._episode = int(options["episode"])
        return self._start(), {"budget": self.R.numpy().copy()}

    def step(self, actions):
        E = self.num_envs
        if self._done:  # next-step autoreset: this call only starts the next episodes
            self._episode += 1
            zeros = np.zeros(E, dtype=bool)
            return self._start(), np.zeros(E), zeros, zeros.copy(), {}
        r = torch.as_tensor(np.asarray(actions), dtype=torch.int64).reshape(E, self.scn.S)
        if not ((r >= 0) & (r <= MAX_BITS)).all():
            raise ValueError(f"action: expected bits per element in 0..{MAX_BITS} per sensor, got {r.tolist()}")
        st = self.state
        if self.guard:
            r = BudgetGuard.cap(r, st.V, self.R, self.T, self.n_z)
        noise = sim.slot_noise(self.tapes, st.t, in_flight=st.t + self.delays >= self.T)
        with torch.no_grad():
            self.state, out = sim.step(self.sys, st, r, noise)
        loss = slot_loss(self.level, out)
        spent = out.bits.sum(-1).to(sim.DTYPE)
        reward = -(loss + self.beta * st.V * spent)
        self._done = self.state.t >= self.T
        trunc = np.full(E, self._done)
        info = {"loss": loss.numpy(), "bits": out.bits.numpy(), "cost": out.cost.numpy(),
                "est_err": out.est_err.numpy(), "rec_err": out.rec_err.mean(-1).numpy(), "V": self.state.V.numpy()}
        return self._obs(), reward.numpy(), np.zeros(E, dtype=bool), trunc, info


class RateEnv(gym.Env):
    """One episode at a time: the vector env with num_envs = 1, unbatched."""

    metadata = {"render_modes": []}

    def __init__(self, **kw: Any):
        self.venv = RateVectorEnv(num_envs=1, **kw)
        self.observation_space = self.venv.single_observation_space
        self.action_space = self.venv.single_action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, info = self.venv.reset(seed=seed, options=options)
        return obs[0], {k: v[0] for k, v in info.items()}

    def step(self, action):
        obs, rew, term, trunc, info = self.venv.step(np.asarray(action)[None])
        return obs[0], float(rew[0]), bool(term[0]), bool(trunc[0]), {k: v[0] for k, v in info.items()}
