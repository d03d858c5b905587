"""Rate policies: each slot, bits per latent element r_t^s for every sensor.

The Lyapunov virtual queue V_t+1 = V_t + Σ_s R_t^s − R (paper, no clipping at 0,
so V_t/T is exactly the average overspend) lives in the simulation state; a
policy sees it in its observation.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from .scenario import MAX_BITS


class PolicyObs(NamedTuple):
    """What a rate agent may see at slot t (U_l,t in the paper)."""

    t: int
    bad: torch.Tensor  # (B, S) bool noise state, i.e. W_t^s
    V: torch.Tensor  # (B,) virtual queue
    x_post: torch.Tensor  # (B, 8) x̂_t-1
    P_post: torch.Tensor  # (B, 8, 8) Σ_t-1|t-1
    x_des: torch.Tensor  # (B, 8) desired state at t


class RatePolicy:
    def init_state(self, batch: int) -> Any:
        return None

    def act(self, obs: PolicyObs, state: Any) -> tuple[torch.Tensor, Any]:
        """(r (B, S) int64 in 0..MAX_BITS, next state)."""
        raise NotImplementedError


class Fixed(RatePolicy):
    """`fixed`: r bits per element for every sensor, every slot."""

    def __init__(self, r: int, n_sensors: int):
        if not 0 <= r <= MAX_BITS:
            raise ValueError(f"rate: expected bits per element in 0..{MAX_BITS}, got {r}")
        self.r, self.S = r, n_sensors

    def act(self, obs, state):
        return torch.full((obs.V.shape[0], self.S), self.r, dtype=torch.int64), state


class Equal(RatePolicy):
    """`equal`: budget R bits per slot split evenly across sensors.

    Where R/S is not a whole number of latent elements, each sensor time-shares
    with an error-diffusion counter (staggered across sensors), so the long-term
    average meets R exactly whenever R T / (S N_z) is whole, else to within one
    element per sensor over the episode.
    """

    def __init__(self, budget: float, n_z: list[int]):
        per_element = np.array([budget / len(n_z) / nz for nz in n_z])
        if budget < 0 or (per_element > MAX_BITS).any():
            limit = len(n_z) * min(n_z) * MAX_BITS
            raise ValueError(f"budget: expected 0..{limit} bits per slot for equal allocation, got {budget}")
        self.e = torch.as_tensor(per_element)
        self.offset = torch.arange(len(n_z), dtype=torch.float64) / len(n_z)

    def init_state(self, batch):
        return self.offset.expand(batch, -1).clone()

    def act(self, obs, acc):
        nxt = acc + self.e
        r = (torch.floor(nxt + 1e-9) - torch.floor(acc + 1e-9)).to(torch.int64)
        return r, nxt


POLICIES = ("fixed", "equal")


def make_policy(name: str, n_z: list[int], rate: int | None, budget: float | None) -> RatePolicy:
    if name == "fixed":
        if rate is None:
            raise ValueError("policy fixed: needs --rate r (bits per element)")
        return Fixed(rate, len(n_z))
    if name == "equal":
        if budget is None:
            raise ValueError("policy equal: needs --budget R (bits per slot, all sensors)")
        return Equal(budget, n_z)
    raise ValueError(f"policy: unknown {name!r} (expected one of {', '.join(POLICIES)})")
