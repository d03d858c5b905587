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

from scc_net.core.plant import mv
from scc_net.core.rows import per_distinct_row


class Decoded(NamedTuple):
    """A decoder's output for one sensor and slot."""

    y_hat: torch.Tensor  # (B, n_y)
    w_hat: torch.Tensor  # (B, n_y) diag Ŵ: the variance the decoder attaches to y_hat
    precision: torch.Tensor | None = None  # (B, n_y, n_y): overrides diag(1/w_hat) when given
    # (M (B, 8, 8), b (B, 8)): the slot's information about x in state space, for decoders that track an
    # estimate rather than reconstruct y (sdp-dpcm): the update adds M to Σ⁻¹ and b − M x̂_t|t-1 to the
    # information vector; y_hat and precision are then not used by the filter.
    state_info: tuple[torch.Tensor, torch.Tensor] | None = None
    # (B,) bool: a coefficient fell in an outer cell of its quantizer, so the value may lie far beyond what was
    # reconstructed (the scenario's `zoom` acts on it); None: the codec does not say.
    overload: torch.Tensor | None = None
    # (B, n_x): the decoder's own estimate of x after this codeword, for decoders that track the fusion's estimate
    # (sdp-dpcm). With one sensor the fusion takes it as its own (`kf_update_mean`).
    estimate: torch.Tensor | None = None


def kf_predict_cov(P: torch.Tensor, m: dict[str, torch.Tensor]) -> torch.Tensor:
    """Σ_t+1|t = F Σ_t|t Fᵀ + Q."""
    F = m["F"]
    return F @ P @ F.T + m["Q"]


def kf_predict_mean(x: torch.Tensor, u_ctl: torch.Tensor, x_des: torch.Tensor, m: dict[str, torch.Tensor]) -> torch.Tensor:
    """x̂_t+1|t = F x̂_t + G u_t + H x_des,t."""
    return mv(m["F"], x) + mv(m["G"], u_ctl) + mv(m["H"], x_des)


def kf_predict(
    x: torch.Tensor, P: torch.Tensor, u_ctl: torch.Tensor, x_des: torch.Tensor, m: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """x̂_t+1|t = F x̂_t + G u_t + H x_des,t;  Σ_t+1|t = F Σ_t|t Fᵀ + Q (model: `scc_net.core.plant`)."""
    return kf_predict_mean(x, u_ctl, x_des, m), kf_predict_cov(P, m)


def _cov_of(d: Decoded) -> tuple[str, torch.Tensor]:
    """What the update's covariance takes from a decoder, as (kind, tensor) for `kf_info`: ("state", M),
    ("full", Λ) or ("diag", diag Ŵ)."""
    if d.state_info is not None:
        return "state", d.state_info[0]
    return ("diag", d.w_hat) if d.precision is None else ("full", d.precision)


def kf_info(P_pred: torch.Tensor, C: Sequence[torch.Tensor], covs: Sequence[torch.Tensor], kinds: Sequence[str],
          sent: Sequence[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Σ_t|t and each sensor's gain term (Cᵀ Λ, or M): the data-free half of the update, row by row.
    kinds[s]: "state" (covs[s] is M), "full" (Λ) or "diag" (diag Ŵ)."""
    info, failed = torch.linalg.inv_ex(P_pred)
    lost = (failed != 0) | _inexact_inverse(P_pred, info)
    gains, terms = [], []
    for C_s, cov, kind, m_s in zip(C, covs, kinds, sent):
        w = m_s.to(P_pred.dtype)
        term = cov if kind == "state" else None
        if term is None:
            CtL = C_s.T * (1.0 / cov).unsqueeze(-2) if kind == "diag" else C_s.T @ cov  # (B, 8, n_y)
            term = CtL @ C_s
        info = info + w[:, None, None] * term
        gains.append(cov if kind == "state" else CtL)
        terms.append(w[:, None, None] * term)
    P, failed = torch.linalg.inv_ex(info)
    lost = lost | (failed != 0)
    if bool(lost.any()):
        P = torch.where(lost[:, None, None], _posterior_without_inverse(P_pred, terms), P)
    return 0.5 * (P + P.transpose(-1, -2)), gains


def inverse(P: torch.Tensor) -> torch.Tensor:
    """P⁻¹ row by row, with the pseudo-inverse for the rows LAPACK finds singular, so that one lost loop in a batch
    (an unobserved unstable mode whose covariance has outgrown float64's precision) does not stop the others;
    on every other row this is `torch.linalg.inv`, bit for bit."""
    P_inv, failed = torch.linalg.inv_ex(P)
    if bool((failed != 0).any()):
        P_inv = torch.where((failed != 0)[..., None, None], torch.linalg.pinv(P, hermitian=True), P_inv)
    return P_inv


def _inexact_inverse(P: torch.Tensor, P_inv: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
    """(B,) rows whose inverse is numerically lost: an unstable mode left unobserved for long (a lost loop) makes
    Σ_t|t-1 so ill-conditioned that Σ⁻¹ is noise, and the information form then fails on some BLAS kernels and
    not on others. A well-posed filter's residual is near 1e-15, so these rows are only the lost ones."""
    eye = torch.eye(P.shape[-1], dtype=P.dtype)
    return ~((P @ P_inv - eye).abs().amax((-1, -2)) <= tol)  # NaN counts as lost


def _posterior_without_inverse(P_pred: torch.Tensor, terms: list[torch.Tensor]) -> torch.Tensor:
    """(Σ⁻¹ + J)⁻¹ = (I + Σ J)⁻¹ Σ, J = Σ_s m_s C_sᵀ Λ_s C_s: the update without inverting Σ_t|t-1."""
    J = sum(terms, torch.zeros_like(P_pred))
    eye = torch.eye(P_pred.shape[-1], dtype=P_pred.dtype)
    return torch.linalg.solve(eye + P_pred @ J, P_pred)


def kf_update_cov(
    P_pred: torch.Tensor, C: Sequence[torch.Tensor], meas: Sequence[Decoded], sent: Sequence[torch.Tensor]
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """(Σ_t|t, gain terms for `kf_update_mean`), computed once per distinct row (`rows.per_distinct_row`)."""
    pairs = [_cov_of(d) for d in meas]
    kinds, covs = [k for k, _ in pairs], [c for _, c in pairs]
    S = len(meas)
    return per_distinct_row(lambda P, *rest: kf_info(P, C, rest[:S], kinds, rest[S:]), P_pred, *covs, *sent)


def kf_update_mean(
    x_pred: torch.Tensor, P: torch.Tensor, C: Sequence[torch.Tensor], meas: Sequence[Decoded],
    sent: Sequence[torch.Tensor], gains: Sequence[torch.Tensor],
) -> torch.Tensor:
    """x̂_t = x̂_t|t-1 + Σ_t|t Σ_s m_s (Cᵀ Λ (ŷ − C x̂_t|t-1), or b − M x̂_t|t-1)."""
    grad = torch.zeros_like(x_pred)
    for C_s, d, m_s, g in zip(C, meas, sent, gains):
        w = m_s.to(x_pred.dtype)
        if d.state_info is not None:
            grad = grad + w[:, None] * (d.state_info[1] - mv(g, x_pred))
            continue
        innov = d.y_hat - mv(C_s, x_pred)
        grad = grad + w[:, None] * (g @ innov.unsqueeze(-1)).squeeze(-1)
    x = x_pred + (P @ grad.unsqueeze(-1)).squeeze(-1)
    if len(meas) == 1 and meas[0].estimate is not None:
        # One sensor whose decoder tracks this estimate: the update above equals its estimate in exact arithmetic
        # only. Both ends of the codec predict with the control of their own estimate, the plant gets the
        # control of this one, and on an unstable plant their rounding difference grows with every slot (the
        # cart-pole: 1e-16 at slot 5, 0.4 at slot 350, then the loop is lost): so this estimate is the decoder's.
        x = torch.where(sent[0][:, None], meas[0].estimate, x)
    return x


def kf_update(
    x_pred: torch.Tensor,
    P_pred: torch.Tensor,
    C: Sequence[torch.Tensor],
    meas: Sequence[Decoded],
    sent: Sequence[torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fuse every sensor's decoded observation; `sent[s]` (B,) bool masks sensors that sent nothing."""
    P, gains = kf_update_cov(P_pred, C, meas, sent)
    return kf_update_mean(x_pred, P, C, meas, sent, gains), P


def cholesky(S: torch.Tensor) -> torch.Tensor:
    """Cholesky factors of a batch of covariances. A loop that has lost its state (an unstable plant below the
    data-rate minimum) drives S to 1e14 and beyond, where rounding leaves it indefinite: those rows get
    symmetrised and a jitter of 1e-12 of their diagonal, so the run goes on and its cost shows the loss."""
    L, info = torch.linalg.cholesky_ex(S)
    if not bool(info.any()):
        return L
    Ss = 0.5 * (S + S.transpose(-1, -2))
    jitter = 1e-12 * torch.diagonal(Ss, dim1=-2, dim2=-1).abs().amax(-1).clamp(min=1e-300)
    fixed = torch.linalg.cholesky_ex(Ss + jitter[:, None, None] * torch.eye(S.shape[-1], dtype=S.dtype))[0]
    return torch.where((info != 0)[:, None, None], fixed, L)
