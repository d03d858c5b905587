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
reports its own increment and the fusion adds them: exact for one sensor (where the fusion takes x̌ itself,
`Decoded.estimate`, not its rounding of it), an approximation (correlated increments counted as independent)
for several.

Which states are coded, by `level`: at L3 (`sdp-dpcm`) those of the controlled objects the sensor
sees (weighted by Θ), or if it sees none, those of the objects it sees (weighted by I), the others only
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
from scc_net.core.kalman import Decoded, inverse
from scc_net.core.plant import Plant, lqr_control, mv
from scc_net.core.quantize import gauss_tables
from scc_net.core.rows import per_distinct_row
from scc_net.core.scenario import MAX_BITS

MAX_DIR_BITS = 12  # most bits one direction may get
NOT_INFORMED = 1e30  # measurement variance of a direction with no bits


def _steady_filter(plant: Plant, C: np.ndarray, sigma2: float, seen: np.ndarray) -> np.ndarray:
    """W̃ = P⁻ − P on the `seen` states: the covariance of the sensor filter's update x̂ − x̂⁻ in steady
    state (an object the sensor does not see gets no update, and its marginal dynamics no steady state)."""
    Cs, F, Q = C[:, seen], plant.F[np.ix_(seen, seen)], plant.Q[np.ix_(seen, seen)]
    W = sigma2 * np.eye(C.shape[0])
    try:
        P_pred = sla.solve_discrete_are(F.T, Cs.T, Q, W)
    except (np.linalg.LinAlgError, ValueError):
        P_pred = _riccati_iterated(F, Cs, Q, W)
    S = Cs @ P_pred @ Cs.T + W
    K = np.linalg.solve(S, Cs @ P_pred).T
    Wt = K @ S @ K.T
    return 0.5 * (Wt + Wt.T)


def _riccati_iterated(F: np.ndarray, C: np.ndarray, Q: np.ndarray, W: np.ndarray, slots: int = 1000) -> np.ndarray:
    """P⁻ after `slots` filter steps from Q: where the sensor cannot detect a mode on the unit circle (a pole's
    IMU and the cart's position) there is no DARE solution, but the update it makes settles all the same."""
    P = Q.copy()
    for _ in range(slots):
        S = C @ P @ C.T + W
        P = F @ (P - P @ C.T @ np.linalg.solve(S, C @ P)) @ F.T + Q
        P = 0.5 * (P + P.T)
    return P


FLOORS = (1e-6, 1e-3)  # of W̃'s largest eigenvalue, tried in turn: the first whose SDP solves


def _full_rank(Wt: np.ndarray, floor: float) -> np.ndarray:
    """W̃ as the SDP's whitening needs it, positive definite: a sensor with fewer rows than the states it
    codes updates only a subspace each slot (the dynamics carry it to the rest), so its W̃ is singular;
    `floor` times its largest eigenvalue on the others stands for that subspace's spread."""
    lam = np.linalg.eigvalsh(Wt)
    if lam[0] > 1e-6 * lam[-1]:
        return Wt
    return Wt + floor * lam[-1] * np.eye(len(Wt))


def _optimal_sensor(A: np.ndarray, Wt: np.ndarray, theta: np.ndarray, rate: float):
    """`bound.optimal_sensor` on W̃ made full rank: the smallest floor first, a larger one where the SDP is
    too ill-conditioned to solve (a sensor seeing many more states than it has rows)."""
    from scc_net.core.bound import optimal_sensor

    for floor in FLOORS:
        try:
            return optimal_sensor(A, _full_rank(Wt, floor), theta, rate)
        except RuntimeError:
            if floor == FLOORS[-1]:
                raise
    raise AssertionError("unreachable")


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


def _fingerprint(plant: Plant) -> bytes:
    """The plant as the tables depend on it: F, the process noise, Θ over the controlled states, the layout."""
    sizes = np.array([o.n for o in plant.objects] + [int(o.controlled) for o in plant.objects], dtype=np.int64)
    return b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in (plant.F, plant.Q, plant.theta_x)) \
        + sizes.tobytes()


def _tables(C: np.ndarray, n_z: int, plant: Plant, regimes: tuple[float, ...],
            level: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(coded states, H (regime, r, directions, coded states), bits (regime, r, directions)) for r = 0..6
    (r = 0: nothing), from the disk cache (`diskcache`) when this code has solved them before."""
    return _tables_of(np.ascontiguousarray(C, dtype=np.float64).tobytes(), C.shape[0], n_z, _fingerprint(plant),
                      regimes, level, plant)


@functools.lru_cache(maxsize=32)
def _tables_of(C_bytes: bytes, n_y: int, n_z: int, fingerprint: bytes, regimes: tuple[float, ...], level: str,
               plant: Plant) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from scc_net.core import bound
    from scc_net.core import plant as plant_module
    from scc_net.core import quantize

    key = (C_bytes, n_y, n_z, fingerprint, regimes, level)
    coded, H, bits = cached_arrays("sdp-dpcm", key, lambda: _solve_tables(C_bytes, n_y, n_z, plant, regimes, level),
                                   code=(sys.modules[__name__], bound, plant_module, quantize))
    return coded, H, bits


def _coded_states(plant: Plant, C: np.ndarray, level: str) -> tuple[np.ndarray, np.ndarray]:
    """(coded, seen): the states the code sends (first) and all the sensor sees, as index arrays."""
    seen_obj = [(o, sl) for o, sl in zip(plant.objects, plant.slices) if np.any(C[:, sl] != 0)]
    seen = np.concatenate([np.arange(sl.start, sl.stop) for _, sl in seen_obj])
    if level == "L2":
        return seen, seen
    ctl = [np.arange(sl.start, sl.stop) for o, sl in seen_obj if o.controlled]
    if not ctl:  # it sees no controlled object: code the first object it sees
        ctl = [np.arange(seen_obj[0][1].start, seen_obj[0][1].stop)]
    coded = np.concatenate(ctl)
    return coded, np.concatenate([coded, np.setdiff1d(seen, coded)])


def _solve_tables(C_bytes: bytes, n_y: int, n_z: int, plant: Plant, regimes: tuple[float, ...],
                  level: str) -> list[np.ndarray]:
    C = np.frombuffer(C_bytes).reshape(n_y, plant.n_x)
    _, mse = gauss_tables(MAX_DIR_BITS)
    coded, seen = _coded_states(plant, C, level)
    n = len(coded)
    A = plant.F[np.ix_(coded, coded)]
    controlled = bool(np.isin(coded, plant.ctl).all())
    theta = plant.theta_x[np.ix_(coded, coded)] if level == "L3" and controlled else np.eye(n)
    # L3 codes N_z directions; L2 every direction the bits can reach (est_mse counts all of them, and N_z·r
    # bits spread over N_z coefficients leave the rest of the block to prediction alone).
    n_dir = min(n_z, n) if level == "L3" else min(n, n_z * MAX_BITS)
    H = np.zeros((len(regimes), MAX_BITS + 1, n_dir, n))
    bits = np.zeros((len(regimes), MAX_BITS + 1, n_dir), dtype=np.int64)
    for i, s2 in enumerate(regimes):
        Wt = _steady_filter(plant, C, s2, seen)[:n, :n]  # the coded block comes first in `seen`
        for r in range(1, MAX_BITS + 1):
            P, Pp = _optimal_sensor(A, Wt, theta, n_z * r)
            L = np.linalg.cholesky(Pp)
            Li = np.linalg.inv(L)
            _, U = np.linalg.eigh(Li @ P @ Li.T)  # ascending: the best-informed directions first
            U = U[:, :n_dir] * np.sign(U[np.abs(U[:, :n_dir]).argmax(0), np.arange(n_dir)])  # canonical sign
            H[i, r] = U.T @ Li  # c = h x̂ has unit prior variance in steady state
            bits[i, r] = _allocate(Pp, H[i, r], theta, n_z * r, mse.numpy())
    return [coded, H, bits]


class SDPPlan(NamedTuple):
    """sdp-dpcm's slot quantities that depend on the covariances, W and r only, shared by both ends."""

    bits: torch.Tensor  # (B, n_c) bits of each direction
    K: torch.Tensor  # the sensor filter's gain
    H: torch.Tensor  # (B, n_c, n_x) coded directions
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
        self.plant, self.m = plant, plant.t
        self.sigma0, self.good, self.bad = sigma0, good, bad
        coded, H, bits = _tables(C, n_z, plant, (good, bad), level)
        Hx = np.zeros(H.shape[:-1] + (plant.n_x,))
        Hx[..., coded] = H
        self.H, self.dir_bits = torch.as_tensor(Hx), torch.as_tensor(bits)
        self.steps, self.mse = gauss_tables(MAX_DIR_BITS)
        self.width = n_z * MAX_BITS

    @property
    def n_c(self) -> int:
        """Directions a slot codes: N_z at L3, at L2 up to the coded block's size (see `_solve_tables`)."""
        return self.H.shape[-2]

    # ---- state: (x̌ prior, Cov(x̂ | codewords) posterior, sensor filter prior cov, x_des); encoder adds x̂ prior
    def init_state(self, x0):
        B, n = x0.shape[0], self.plant.n_x
        P0 = self.sigma0 * torch.eye(n, dtype=x0.dtype).expand(B, n, n).clone()
        shared = (x0, x0.new_zeros(B, n, n), P0, self.plant.x_des0(x0))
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
        K = torch.linalg.solve(S, PC.transpose(-1, -2)).transpose(-1, -2)  # (B, n_x, n_y)
        Pf_post = Pf_pred - K @ PC.transpose(-1, -2)
        Pf_post = 0.5 * (Pf_post + Pf_post.transpose(-1, -2))
        F = self.m["F"]
        Ppx = F @ Pc @ F.T + (Pf_pred - Pf_post)  # Cov(x̂_t | codewords before t)
        regime = (w[:, 0] > 0.5 * (self.good + self.bad)).long()
        H = self.H[regime, r]  # (B, n_c, n_x)
        bits = self.dir_bits[regime, r]  # (B, n_c)
        s = torch.sqrt(((H @ Ppx) * H).sum(-1).clamp(min=1e-300))  # row-wise: the same bits at any batch size
        var = torch.where(bits > 0, self.mse[bits] * s**2, torch.full_like(s, NOT_INFORMED))
        Sz = H @ Ppx @ H.transpose(-1, -2) + torch.diag_embed(var)
        Kz = torch.linalg.solve(Sz, H @ Ppx).transpose(-1, -2)  # (B, n_x, n_c)
        Pc = Ppx - Kz @ H @ Ppx
        Pc = 0.5 * (Pc + Pc.transpose(-1, -2))
        # What this codeword tells the fusion about x, in information form (see the module docstring).
        info_post = inverse(Pc + Pf_post)
        info_prior = inverse(Ppx + Pf_post)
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
        out = Decoded(mv(self.C, x_c), p.w_hat, state_info=(p.M, b), estimate=x_c)
        u = lqr_control(x_c, x_des, self.m)
        m = self.m
        x_next = mv(m["F"], x_c) + mv(m["G"], u) + mv(m["H"], x_des)
        return out, (x_next, p.Pc, p.Pf_next, mv(m["A"], x_des)), u

    def advance_encoder(self, state, shared_next, xf, u):
        m = self.m
        return mv(m["F"], xf) + mv(m["G"], u) + mv(m["H"], state[1][3]), shared_next
