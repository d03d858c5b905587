"""Kalman fusion over all sensors' reconstructed observations (batched, differentiable).

The update runs in information form,

    Σ_t|t⁻¹ = Σ_t|t-1⁻¹ + Σ_s m_s C_sᵀ Λ_s C_s,
    x̂_t    = x̂_t|t-1 + Σ_t|t Σ_s m_s C_sᵀ Λ_s (ŷ_s − C_s x̂_t|t-1),

which equals the paper's gain form with block-diagonal W_t = diag(Λ_1⁻¹, …),
skips a sensor that sent nothing (m_s = 0) without changing shapes, and accepts a
rank-deficient precision Λ_s (a codec that conveys only some directions of y).
Λ_s = diag(1/Ŵ_s) for a decoder that reports its own uncertainty diag Ŵ.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from .plant import mv


class Decoded(NamedTuple):
    """A decoder's output for one sensor and slot."""

    y_hat: torch.Tensor  # (B, n_y)
    w_hat: torch.Tensor  # (B, n_y) diag Ŵ: the variance the decoder attaches to y_hat
    precision: torch.Tensor | None = None  # (B, n_y, n_y): overrides diag(1/w_hat) when given
    # (M (B, 8, 8), b (B, 8)): the slot's information about x in state space, for decoders that track an
    # estimate rather than reconstruct y (sdp-dpcm): the update adds M to Σ⁻¹ and b − M x̂_t|t-1 to the
    # information vector; y_hat and precision are then not used by the filter.
    state_info: tuple[torch.Tensor, torch.Tensor] | None = None


def kf_predict(
    x: torch.Tensor, P: torch.Tensor, u_ctl: torch.Tensor, x_des: torch.Tensor, m: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """x̂_t+1|t = F x̂_t + G u_t + H x_des,t;  Σ_t+1|t = F Σ_t|t Fᵀ + Q (model: `scc_net.plant`)."""
    F = m["F"]
    x_pred = mv(F, x) + mv(m["G"], u_ctl) + mv(m["H"], x_des)
    P_pred = F @ P @ F.T + m["Q"]
    return x_pred, P_pred


def kf_update(
    x_pred: torch.Tensor,
    P_pred: torch.Tensor,
    C: Sequence[torch.Tensor],
    meas: Sequence[Decoded],
    sent: Sequence[torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fuse every sensor's decoded observation; `sent[s]` (B,) bool masks sensors that sent nothing."""
    info = torch.linalg.inv(P_pred)
    grad = torch.zeros_like(x_pred)
    for C_s, d, m_s in zip(C, meas, sent):
        w = m_s.to(x_pred.dtype)
        if d.state_info is not None:
            M, b = d.state_info
            info = info + w[:, None, None] * M
            grad = grad + w[:, None] * (b - mv(M, x_pred))
            continue
        if d.precision is None:
            CtL = C_s.T * (1.0 / d.w_hat).unsqueeze(-2)  # (B, 8, n_y)
        else:
            CtL = C_s.T @ d.precision
        innov = d.y_hat - mv(C_s, x_pred)
        info = info + w[:, None, None] * (CtL @ C_s)
        grad = grad + w[:, None] * (CtL @ innov.unsqueeze(-1)).squeeze(-1)
    P = torch.linalg.inv(info)
    P = 0.5 * (P + P.transpose(-1, -2))
    return x_pred + (P @ grad.unsqueeze(-1)).squeeze(-1), P
