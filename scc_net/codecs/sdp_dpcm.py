"""`sdp-dpcm`: code the sensor's own Kalman estimate along the rate-cost SDP's optimal virtual sensor.

The encoder runs the full Kalman filter on its raw observations, x̂_t, a sufficient
statistic of everything it has seen (dpcm, by contrast, throws away whatever part of each
slot's innovation it does not send). Both ends track the controller's copy of x̂,
x̌_t = E[x̂_t | codewords], which for one sensor is exactly the fusion's estimate. Each slot
the encoder sends the whitened prediction error c_j = h_j (x̂_t − x̌_t|t-1) / s_j along the
directions h_j of the SDP's optimal virtual sensor (`bound.optimal_sensor`: the eigenvectors
of the prior-whitened optimal posterior covariance), with the R = N_z r bits split across
them greedily by the steady-state Θ-weighted error they remove. The fixed-length codeword is
those directions' indices (N_z of them at L3, up to 8 at L2, below), MSB first, exactly R bits,
so it crosses the link shim like every codec.

Both ends know W_t (side information, as for every codec) and the plant model; the control
u_t = −K(x̌_ctl − x_des) is recomputed from x̌ at each end, so no downlink is needed: for one
sensor it *is* the applied control. The decoder hands the fusion the information the codeword
carries about x in state space, (M, b) with M = Σ̌⁻¹ − Σ⁻⁻¹ and b = Σ̌⁻¹x̌ − Σ⁻⁻¹x̌_t|t-1
(see `Decoded.state_info`), so that the fusion's update reproduces x̌ and its covariance
(Σ = Cov(x̂ | codewords) + the sensor filter's own error). With several sensors each decoder
reports its own increment and the fusion adds them: exact for one sensor, an approximation
(correlated increments counted as independent) for several.

Which block is coded, by `level`: at L3 (`sdp-dpcm`) the controlled vehicle's (weighted by Θ)
for a sensor that sees it, else the autonomous vehicle's (weighted by I), the other block only
predicted; at L2 (`sdp-dpcm-l2`) every state the sensor sees, weighted by I (est_mse), so the
SDP is that of the L2 bound (`bound.estimation_bound`) restricted to what the sensor sees.
"""
from __future__ import annotations

import functools
import sys
from typing import NamedTuple

import numpy as np
import scipy.linalg as sla
import torch

from scc_net.codecs.linear import BitRowWire, PredictiveCodec, Slot
from scc_net.core.diskcache import cached_arrays
from scc_net.core.kalman import Decoded
from scc_net.core.plant import Plant, lqr_control, mv
from scc_net.core.quantize import gauss_tables
from scc_net.core.rows import per_distinct_row
from scc_net.core.scenario import MAX_BITS

MAX_DIR_BITS = 12  # most bits one direction may get
NOT_INFORMED = 1e30  # measurement variance of a direction with no bits


def _steady_filter(plant: Plant, C: np.ndarray, sigma2: float, seen: np.ndarray) -> np.ndarray:
    """W̃ = P⁻ − P on the `seen` states: the covariance of the sensor filter's update x̂ − x̂⁻ in steady
    state (a vehicle the sensor does not see gets no update, and its marginal dynamics no steady state)."""
    Cs, F = C[:, seen], plant.F[np.ix_(seen, seen)]
    W = sigma2 * np.eye(C.shape[0])
    P_pred = sla.solve_discrete_are(F.T, Cs.T, plant.Q[np.ix_(seen, seen)], W)
    S = Cs @ P_pred @ Cs.T + W
    K = np.linalg.solve(S, Cs @ P_pred).T
    Wt = K @ S @ K.T
    return 0.5 * (Wt + Wt.T)


def _allocate(Pp: np.ndarray, H: np.ndarray, theta: np.ndarray, R: int, mse: np.ndarray) -> np.ndarray:
    """Integer bits per direction (sum R), one bit at a time to the direction that most lowers tr(Θ P)."""
    bits = np.zeros(len(H), dtype=np.int64)
    info0 = np.linalg.inv(Pp)

    def cost(b: np.ndarray) -> float:
        info = info0 + sum(np.outer(h, h) / mse[k] for h, k in zip(H, b) if k > 0)
        return float(np.trace(theta @ np.linalg.inv(info)))

    for _ in range(R):
        trials = [cost(bits + np.eye(len(H), dtype=np.int64)[j]) if bits[j] < MAX_DIR_BITS else np.inf
                  for j in range(len(H))]
        bits[int(np.argmin(trials))] += 1
    return bits


@functools.lru_cache(maxsize=32)
def _tables(C_bytes: bytes, n_y: int, n_z: int, dt: float, q: float, q_goal: float, r_goal: float,
            regimes: tuple[float, ...], level: str) -> tuple[slice, np.ndarray, np.ndarray]:
    """(coded block, H (regime, r, directions, block size), bits (regime, r, directions)) for r = 0..6
    (r = 0: nothing), from the disk cache (`diskcache`) when this code has solved them before."""
    from scc_net.core import bound
    from scc_net.core import plant
    from scc_net.core import quantize

    key = (C_bytes, n_y, n_z, dt, q, q_goal, r_goal, regimes, level)
    start, H, bits = cached_arrays("sdp-dpcm", key, lambda: _solve_tables(*key),
                                   code=(sys.modules[__name__], bound, plant, quantize))
    return slice(int(start), int(start) + H.shape[-1]), H, bits


def _solve_tables(C_bytes: bytes, n_y: int, n_z: int, dt: float, q: float, q_goal: float, r_goal: float,
                  regimes: tuple[float, ...], level: str) -> list[np.ndarray]:
    from scc_net.core.bound import optimal_sensor

    C = np.frombuffer(C_bytes).reshape(n_y, 8)
    plant = Plant(dt, q, q_goal, r_goal)
    _, mse = gauss_tables(MAX_DIR_BITS)
    sees = [bool(np.any(C[:, v] != 0)) for v in (slice(0, 4), slice(4, 8))]
    seen = np.concatenate([np.arange(4 * v, 4 * v + 4) for v in (0, 1) if sees[v]])
    if level == "L2":
        blk = slice(int(seen[0]), int(seen[-1]) + 1)  # what it sees: one vehicle, or both
    else:
        blk = slice(0, 4) if sees[0] else slice(4, 8)
    n = blk.stop - blk.start
    A = plant.F[blk, blk]
    theta = plant.theta if level == "L3" and blk.start == 0 else np.eye(n)
    # L3 codes N_z directions; L2 every direction the bits can reach (est_mse counts all of them, and N_z·r
    # bits spread over N_z coefficients leave the rest of the block to prediction alone).
    n_dir = n_z if level == "L3" else min(n, n_z * MAX_BITS)
    H = np.zeros((len(regimes), MAX_BITS + 1, n_dir, n))
    bits = np.zeros((len(regimes), MAX_BITS + 1, n_dir), dtype=np.int64)
    for i, s2 in enumerate(regimes):
        Wt = _steady_filter(plant, C, s2, seen)[:n, :n]  # the coded block comes first in `seen`
        for r in range(1, MAX_BITS + 1):
            P, Pp = optimal_sensor(A, Wt, theta, n_z * r)
            L = np.linalg.cholesky(Pp)
            Li = np.linalg.inv(L)
            _, U = np.linalg.eigh(Li @ P @ Li.T)  # ascending: the best-informed directions first
            U = U[:, :n_dir] * np.sign(U[np.abs(U[:, :n_dir]).argmax(0), np.arange(n_dir)])  # canonical sign
            H[i, r] = U.T @ Li  # c = h x̂ has unit prior variance in steady state
            bits[i, r] = _allocate(Pp, H[i, r], theta, n_z * r, mse.numpy())
    return [np.array(blk.start), H, bits]


class SDPPlan(NamedTuple):
    """sdp-dpcm's slot quantities that depend on the covariances, W and r only, shared by both ends."""

    bits: torch.Tensor  # (B, n_c) bits of each direction
    K: torch.Tensor  # the sensor filter's gain
    H: torch.Tensor  # (B, n_c, 8) coded directions
    s: torch.Tensor  # their prior standard deviations
    Kz: torch.Tensor  # the gain of x̌ on the codeword
    Pc: torch.Tensor  # Cov(x̂ | codewords) after it
    M: torch.Tensor  # the fusion's information increment
    info_post: torch.Tensor
    info_prior: torch.Tensor
    w_hat: torch.Tensor  # diag C Σ̌ Cᵀ, for the record
    Pf_next: torch.Tensor  # the sensor filter's next prior covariance


class SDPDPCM(BitRowWire, PredictiveCodec):
    """Fixed-length R = N_z r bits per slot; q holds the codeword's bits (B, N_z·6), zero-padded (`BitRowWire`)."""

    dir_cap = MAX_DIR_BITS

    def __init__(self, C: np.ndarray, n_z: int, plant: Plant, sigma0: float, good: float, bad: float,
                 level: str = "L3"):
        super().__init__(C.shape[0], n_z)
        if level not in ("L2", "L3"):
            raise ValueError(f"level: expected L2 or L3, got {level!r}")
        self.C = torch.as_tensor(C)
        self.m = plant.t
        self.sigma0, self.good, self.bad = sigma0, good, bad
        blk, H, bits = _tables(np.ascontiguousarray(C, dtype=np.float64).tobytes(), C.shape[0], n_z, plant.dt,
                               plant.q, plant.q_goal, plant.r_goal, (good, bad), level)
        H8 = np.zeros(H.shape[:-1] + (8,))
        H8[..., blk] = H
        self.H, self.dir_bits = torch.as_tensor(H8), torch.as_tensor(bits)
        self.steps, self.mse = gauss_tables(MAX_DIR_BITS)
        self.width = n_z * MAX_BITS

    @property
    def n_c(self) -> int:
        """Directions a slot codes: N_z at L3, at L2 up to the coded block's size (see `_solve_tables`)."""
        return self.H.shape[-2]

    # ---- state: (x̌ prior, Cov(x̂ | codewords) posterior, sensor filter prior cov, x_des); encoder adds x̂ prior
    def init_state(self, x0):
        B = x0.shape[0]
        P0 = self.sigma0 * torch.eye(8, dtype=x0.dtype).expand(B, 8, 8).clone()
        shared = (x0, x0.new_zeros(B, 8, 8), P0, x0)
        return (x0, shared), shared

    def shared(self, state):
        return state[1]

    def prepare(self, w, r, shared):
        """Everything both ends compute before the codeword (filter gain, priors, directions, bits, and the
        covariances the codeword leads to): functions of (Σ̌, Σ_f, W, r) alone, computed once per distinct
        row (`rows.per_distinct_row`); the data enters only in `coefficients` and `interpret`."""
        p = per_distinct_row(self._plan, shared[1], shared[2], w, r)
        return Slot(p.bits, p)

    def _plan(self, Pc, Pf_pred, w, r):
        C = self.C
        PC = Pf_pred @ C.T
        S = C @ PC + torch.diag_embed(w)
        K = torch.linalg.solve(S, PC.transpose(-1, -2)).transpose(-1, -2)  # (B, 8, n_y)
        Pf_post = Pf_pred - K @ PC.transpose(-1, -2)
        Pf_post = 0.5 * (Pf_post + Pf_post.transpose(-1, -2))
        F = self.m["F"]
        Ppx = F @ Pc @ F.T + (Pf_pred - Pf_post)  # Cov(x̂_t | codewords before t)
        regime = (w[:, 0] > 0.5 * (self.good + self.bad)).long()
        H = self.H[regime, r]  # (B, n_c, 8)
        bits = self.dir_bits[regime, r]  # (B, n_c)
        s = torch.sqrt(((H @ Ppx) * H).sum(-1).clamp(min=1e-300))  # row-wise: the same bits at any batch size
        var = torch.where(bits > 0, self.mse[bits] * s**2, torch.full_like(s, NOT_INFORMED))
        Sz = H @ Ppx @ H.transpose(-1, -2) + torch.diag_embed(var)
        Kz = torch.linalg.solve(Sz, H @ Ppx).transpose(-1, -2)  # (B, 8, n_c)
        Pc = Ppx - Kz @ H @ Ppx
        Pc = 0.5 * (Pc + Pc.transpose(-1, -2))
        # What this codeword tells the fusion about x, in information form (see the module docstring).
        info_post = torch.linalg.inv(Pc + Pf_post)
        info_prior = torch.linalg.inv(Ppx + Pf_post)
        M = info_post - info_prior
        M = 0.5 * (M + M.transpose(-1, -2))
        w_hat = ((C @ (Pc + Pf_post)) * C).sum(-1)  # diag C Σ̌ Cᵀ, for the record
        Pf_next = F @ Pf_post @ F.T + self.m["Q"]
        return SDPPlan(bits, K, H, s, Kz, Pc, M, info_post, info_prior, w_hat, Pf_next)

    def coefficients(self, y, w, state, slot):
        xf_pred, shared = state
        p = slot.model
        xf = xf_pred + (p.K @ (y - mv(self.C, xf_pred)).unsqueeze(-1)).squeeze(-1)
        return (p.H @ (xf - shared[0]).unsqueeze(-1)).squeeze(-1) / p.s, xf

    def interpret(self, c_hat, w, r, shared, slot):
        p = slot.model
        x_p, _, _, x_des = shared
        x_c = x_p + (p.Kz @ (p.s * c_hat).unsqueeze(-1)).squeeze(-1)
        b = mv(p.info_post, x_c) - mv(p.info_prior, x_p)
        out = Decoded(mv(self.C, x_c), p.w_hat, state_info=(p.M, b))
        u = lqr_control(x_c, x_des, self.m["K"])
        m = self.m
        x_next = mv(m["F"], x_c) + mv(m["G"], u) + mv(m["H"], x_des)
        return out, (x_next, p.Pc, p.Pf_next, mv(m["A"], x_des)), u

    def advance_encoder(self, state, shared_next, xf, u):
        m = self.m
        return mv(m["F"], xf) + mv(m["G"], u) + mv(m["H"], state[1][3]), shared_next
