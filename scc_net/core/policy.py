"""The rate-policy interface: each slot, bits per latent element r_t^s for every sensor.

The Lyapunov virtual queue V_t+1 = V_t + Σ_s R_t^s − R (paper, no clipping at 0,
so V_t/T is exactly the average overspend) lives in the simulation state; a
policy sees it in its observation.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import torch

from scc_net.core.scenario import MAX_BITS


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
