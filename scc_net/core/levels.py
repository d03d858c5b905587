"""The paper's three semantic levels and the loss each one scores.

  L1  reconstruction: ‖y − ŷ‖²/N_y, averaged over sensors
  L2  estimation:     ‖x − x̂‖²/8
  L3  control:        the LQR stage cost
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

    from scc_net.core.sim import Rollout, SlotOut

LEVELS = ("L1", "L2", "L3")


def check_level(level: str, what: str = "level") -> str:
    if level not in LEVELS:
        raise ValueError(f"{what}: expected one of {', '.join(LEVELS)}, got {level!r}")
    return level


def slot_loss(level: str, out: SlotOut) -> torch.Tensor:
    """L_l,t of one slot, per episode (B,)."""
    if level == "L1":
        return out.rec_err.mean(-1)
    return out.est_err if level == "L2" else out.cost


def episode_loss(level: str, ro: Rollout) -> torch.Tensor:
    """The level's loss per slot of each episode of a rollout, (E,)."""
    return {"L1": ro.rec.mean(-1), "L2": ro.est, "L3": ro.cost}[level]
