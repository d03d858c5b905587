"""The classical codecs: uc, none, pca, dpcm, dpcm-alloc (the interface is `scc_net.core.codec.Codec`)."""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from scc_net.core.codec import Codec, State
from scc_net.core.kalman import Decoded, cholesky, kf_info, kf_predict_cov, kf_predict_mean, kf_update_mean
from scc_net.core.plant import Plant, lqr_control, mv
from scc_net.core.quantize import (allocate_bits, from_bit_row, outer_cell, gauss_dequantize, gauss_quantize, gauss_tables, midrise_quantize, midrise_reconstruct, pack_bit_rows, to_bit_row, unpack_bit_row)
from scc_net.core.rows import per_distinct_row
from scc_net.core.scenario import MAX_BITS

class Uncompressed(Codec):
    """`uc`: y as float64, unconstrained (64 N_y bits per slot, every slot)."""

    always_sends = True
    downlink = "stateless"

    def __init__(self, n_y: int):
        super().__init__(n_y, n_y)

    def encode(self, y, w, r, state):
        return y, state

    def decode(self, q, w, r, state):
        return Decoded(q, w), state

    def bits(self, r):
        return torch.full_like(r, 64 * self.n_y)

    def sent(self, r):
        return torch.ones_like(r, dtype=torch.bool)

    def pack(self, q, r):
        return [row.astype(">f8").tobytes() for row in q]

    def unpack(self, data, r):
        if len(data) != 8 * self.n_y:
            raise ValueError(f"uc codeword of {len(data)} bytes, expected {8 * self.n_y}")
        return np.frombuffer(data, dtype=">f8").astype(np.float64)


class Silent(Codec):
    """`none`: nothing is ever sent; the filter runs on prediction alone."""

    downlink = "stateless"

    def __init__(self, n_y: int):
        super().__init__(n_y, 0)

    def encode(self, y, w, r, state):
        return y.new_zeros(y.shape[0], 0), state

    def decode(self, q, w, r, state):
        return Decoded(torch.zeros_like(w), w), state

    def bits(self, r):
        return torch.zeros_like(r)

    def sent(self, r):
        return torch.zeros_like(r, dtype=torch.bool)

    def pack(self, q, r):
        return [b""] * q.shape[0]

    def unpack(self, data, r):
        return np.zeros(0)


class PCA(Codec):
    """`pca`: the N_z principal components of y (fitted on uncompressed trajectories),
    each scaled to unit variance and quantized with the Gaussian-optimal uniform quantizer.

    Ŵ is the reconstruction-error covariance on the fitting data (discarded
    components plus quantization error), handed to the filter as a full precision.
    """

    downlink = "stateless"

    def __init__(self, Y: np.ndarray, n_z: int):
        super().__init__(Y.shape[1], n_z)
        mu = Y.mean(0)
        cov = np.cov(Y, rowvar=False)
        lam, V = np.linalg.eigh(cov)
        lam, V = lam[::-1], V[:, ::-1]
        keep = V[:, :n_z]
        resid = cov - keep @ np.diag(lam[:n_z]) @ keep.T
        self.mu = torch.as_tensor(mu)
        self.V = torch.as_tensor(keep.copy())
        self.sd = torch.as_tensor(np.sqrt(lam[:n_z]).copy())
        self.steps, mse = gauss_tables(MAX_BITS)
        err = [resid + keep @ np.diag(lam[:n_z] * float(m)) @ keep.T for m in mse.numpy()]
        self.err_cov = torch.as_tensor(np.stack(err))  # (MAX_BITS + 1, n_y, n_y)
        self.err_prec = torch.linalg.inv(self.err_cov)

    def encode(self, y, w, r, state):
        c = mv(self.V.T, y - self.mu) / self.sd
        return gauss_quantize(c, r, self.steps), state

    def decode(self, q, w, r, state):
        c = gauss_dequantize(q, r, self.steps)
        y_hat = self.mu + mv(self.V, c * self.sd)
        cov = self.err_cov[r]
        return Decoded(y_hat, torch.diagonal(cov, dim1=-2, dim2=-1), self.err_prec[r]), state


class Slot(NamedTuple):
    """What both ends of a predictive codec compute before the codeword, from their shared state alone."""

    bits: torch.Tensor  # (B, n_z) bits of each coefficient (0: not sent)
    model: tuple  # the codec's own per-slot quantities (bases, gains, covariances)


class PredictiveCodec(Codec):
    """A codec that sends n_z unit-variance coefficients c of an error both ends can predict.

    The encoder holds a replica of the decoder, so both ends track the same shared state
    without feedback. One slot, at both ends: `prepare` (bases and bits, from the shared
    state and W_t only); at the encoder `coefficients` then `quantize`; at both `reconstruct`
    and `interpret` (the decoder's exact information for the fusion and its next state).
    The Kalman-aided learned codecs (`scc_net.codecs.kalman_aided`) wrap exactly these pieces.
    """

    steps: torch.Tensor  # quantizer step by bits, `gauss_tables`
    mse: torch.Tensor  # its relative MSE δ_b

    @property
    def n_c(self) -> int:
        """Coefficients a slot (each with its own bits in `Slot.bits`): N_z unless the code splits its bits."""
        return self.n_z

    def shared(self, state: State) -> State:
        """The decoder replica's state inside the encoder's."""
        return state

    def prepare(self, w: torch.Tensor, r: torch.Tensor, shared: State) -> Slot:
        raise NotImplementedError

    def coefficients(self, y: torch.Tensor, w: torch.Tensor, state: State, slot: Slot) -> tuple[torch.Tensor, Any]:
        """(c (B, n_z), what the encoder keeps of this slot for `advance_encoder`)."""
        raise NotImplementedError

    def interpret(self, c_hat: torch.Tensor, w: torch.Tensor, r: torch.Tensor, shared: State,
                  slot: Slot) -> tuple[Decoded, State, Any]:
        """(what the fusion gets, the next shared state, what the encoder needs of it)."""
        raise NotImplementedError

    def advance_encoder(self, state: State, shared_next: State, local: Any, extra: Any) -> State:
        return shared_next

    def to_wire(self, idx: torch.Tensor, slot: Slot) -> torch.Tensor:
        return idx

    def from_wire(self, q: torch.Tensor, slot: Slot) -> torch.Tensor:
        return q

    def quantize(self, c: torch.Tensor, slot: Slot) -> torch.Tensor:
        return midrise_quantize(c, slot.bits, self.steps)

    def reconstruct(self, idx: torch.Tensor, slot: Slot) -> torch.Tensor:
        return midrise_reconstruct(idx, slot.bits, self.steps)

    def encode(self, y, w, r, state):
        shared = self.shared(state)
        slot = self.prepare(w, r, shared)
        c, local = self.coefficients(y, w, state, slot)
        idx = self.quantize(c, slot)
        d, nxt, extra = self.interpret(self.reconstruct(idx, slot), w, r, shared, slot)
        q = self.to_wire(idx, slot)
        self.replica = Replica(shared, w, r, q, d, nxt)
        return q, self.advance_encoder(state, nxt, local, extra)

    def decode(self, q, w, r, state):
        hit = replayed(self, q, w, r, state)
        if hit is not None:
            return hit
        slot = self.prepare(w, r, state)
        d, nxt, _ = self.interpret(self.reconstruct(self.from_wire(q, slot), slot), w, r, state, slot)
        return d, nxt


class Replica(NamedTuple):
    """What the encoder's decoder replica just computed, and from what: in-process (`scc-net sim`, training)
    the real decoder then gets the very same inputs and may take the result instead of computing it twice."""

    state: Any
    w: torch.Tensor
    r: torch.Tensor
    q: torch.Tensor
    out: Decoded
    nxt: Any


def replayed(codec: Codec, q: torch.Tensor, w: torch.Tensor, r: torch.Tensor, state: Any) -> tuple[Decoded, Any] | None:
    """The replica's (Decoded, next state) if decode's inputs are exactly the ones it decoded, else None.
    Decoding is a pure function of (q, W, r, state), so this changes no bit; it only saves the work."""
    rep = getattr(codec, "replica", None)
    if rep is None or not _same(rep.state, state) or rep.w is not w or rep.q is not q or not torch.equal(rep.r, r):
        return None
    return rep.out, rep.nxt


def _same(a: Any, b: Any) -> bool:
    """The very same objects: `a is b`, or tuples of the very same objects (a state assembled anew each slot)."""
    if a is b:
        return True
    return isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b) and all(x is y for x, y in zip(a, b))


class BitRowWire:
    """The wire of a predictive code whose directions get different bits (`Slot.bits`): the slot's N_z r bits one
    direction after another, MSB first, in a zero-padded row of width N_z·MAX_BITS (`quantize.to_bit_row`).
    Shared by sdp-dpcm and dpcm-alloc; `dir_cap` is the most bits one direction may get."""

    n_z: int
    width: int
    dir_cap: int

    def to_wire(self, idx, slot):
        return to_bit_row(idx, slot.bits, self.width, self.dir_cap)

    def from_wire(self, q, slot):
        return from_bit_row(q, slot.bits, self.dir_cap)

    def silence(self):
        return torch.zeros(1, self.width, dtype=torch.float64)  # the wire's full bit row, all zero

    def pack(self, q, r):
        return pack_bit_rows(q, self.n_z * np.asarray(r))

    def unpack(self, data, r):
        return unpack_bit_row(data, self.n_z * r, self.width)  # checks the length and zero padding


class DPCMPlan(NamedTuple):
    """dpcm's slot quantities that depend on (Σ̃, W, r) only, shared by both ends."""

    bits: torch.Tensor  # (B, n_z) bits of each coefficient
    L: torch.Tensor  # Cholesky factor of S = C Σ̃ Cᵀ + W
    Li: torch.Tensor  # L⁻¹
    D: torch.Tensor  # (B, n_y, n_z) the coded directions
    prec: torch.Tensor  # Λ handed to the fusion
    w_hat: torch.Tensor  # diag Ŵ, for the record
    P_post: torch.Tensor  # the local filter's Σ̃_t|t
    gains: list  # its update's gain term (`kalman.kf_info`)
    P_next: torch.Tensor  # Σ̃_t+1|t


class DPCM(PredictiveCodec):
    """`dpcm`: predictive coding of the Kalman innovation.

    Encoder and decoder run the same local Kalman filter on this sensor's
    *decoded* data only, so they stay in lockstep without feedback. The local
    model has the controlled objects follow u = −K(x̃_ctl − x_des) on the local
    estimate (exact for one sensor, where the local filter is the fusion's; the
    sensor never sees u_ctl). Each slot:
      ν = y − C x̃_t|t-1,  S = C Σ̃ Cᵀ + W = L Lᵀ  (whitening),  G = L⁻¹ C Σ̃,
      D = top-N_z eigenvectors of G Θ̄ Gᵀ, Θ̄ = Θ_x/tr Θ + 0.1 I/n_x (Θ_x: Θ on the controlled states): the directions
          whose measurement most reduces the controller's weighted error (sign canonical),
      c = Dᵀ L⁻¹ ν  (unit variance), quantized with the Gaussian-optimal step.
    The decoder hands the filter ŷ = C x̃ + L D ĉ with the exact precision of that
    projected measurement, Λ = L⁻ᵀ D (I − M + δ_r I)⁻¹ Dᵀ L⁻¹ (rank N_z), M = Dᵀ L⁻¹ C Σ̃ Cᵀ L⁻ᵀ D.

    `level` picks the error the directions serve, the paper's three: L3 the Θ̄-weighted state error
    above (`dpcm`); L2 the state error itself, Θ̄ = I/n_x (est_mse); L1 the reconstruction of y, whose
    error L(e − D ĉ) weighs whitened directions by LᵀL (rec_mse), in place of G Θ̄ Gᵀ.
    """

    def __init__(self, C: np.ndarray, n_z: int, plant: Plant, sigma0: float, mse_weight: float = 0.1,
                 level: str = "L3"):
        super().__init__(C.shape[0], n_z)
        if level not in ("L1", "L2", "L3"):
            raise ValueError(f"level: expected L1, L2 or L3, got {level!r}")
        self.C = torch.as_tensor(C)
        self.plant, self.m = plant, plant.t
        self.sigma0 = sigma0
        self.steps, self.mse = gauss_tables(MAX_BITS)
        self.eye_y = torch.eye(self.n_y, dtype=torch.float64)
        self.level = level
        # Direction weight (L2, L3): Θ (the controller's share of the LQR cost) on the controlled
        # objects plus a small MSE term so the other directions still get refined (L3), or the MSE alone (L2).
        n = plant.n_x
        theta = plant.theta_x / np.trace(plant.theta_x)
        self.weight = torch.as_tensor(theta + mse_weight * np.eye(n) / n if level == "L3" else np.eye(n) / n)

    downlink = "prior"  # with a downlink its local filter is the fusion's own: the multi-sensor fusion is exact
    # Say in `Decoded.overload` which rows hit an outer cell: only the scenario's zoom reads it, and the test costs
    # about 40 µs a sensor and slot at B = 1, so `make_codec` turns it on where zoom > 1.
    flags_overload = False

    def init_state(self, x0):
        n = self.plant.n_x
        P0 = self.sigma0 * torch.eye(n, dtype=x0.dtype).expand(x0.shape[0], n, n)
        s = (x0, P0, self.plant.x_des0(x0))  # local prior x̃_t|t-1, Σ̃_t|t-1, reference x_des,t
        return s, s

    def prior_state(self, x, P, x_des):
        s = (x, P, x_des)
        return s, s

    def prepare(self, w, r, state):
        """Bases, precision and the local filter's covariances: functions of (Σ̃, W, r) alone, computed once
        per distinct row (`rows.per_distinct_row`); the data enters only in `coefficients` and `interpret`."""
        p = per_distinct_row(self._plan, state[1], w, r)
        return Slot(p.bits, p)

    def _basis(self, P, w):
        """(L, L⁻¹, D (B, n_y, n_c), their weights λ (B, n_c)): the whitening and the coded directions, from Σ̃, W."""
        PC = P @ self.C.T  # (B, n_x, n_y)
        CPC = self.C @ PC
        L = cholesky(CPC + torch.diag_embed(w))
        Li = torch.linalg.solve_triangular(L, self.eye_y.expand_as(L), upper=False)
        if self.level == "L1":
            Q = L.transpose(-1, -2) @ L
        else:
            G = Li @ PC.transpose(-1, -2)  # (B, n_y, n_x): whitened innovation vs state error
            Q = G @ self.weight @ G.transpose(-1, -2)
        lam, U = torch.linalg.eigh(Q)
        D, lam = U[:, :, -self.n_c:], lam[:, -self.n_c:]
        # Eigenvectors have no sign of their own, and LAPACK builds pick differently: fix each
        # column's largest entry positive, so the bitstream is the same on every machine.
        D = D * torch.sign(torch.gather(D, -2, D.abs().argmax(dim=-2, keepdim=True)))
        return L, Li, D, lam

    def _bits(self, lam, r):
        """(B, n_c) bits per direction: r each."""
        return r.unsqueeze(-1).expand(-1, self.n_z)

    def _sent(self, D, bits):
        """D as sent: every direction gets bits."""
        return D

    def _projection(self, P, Li, D, bits):
        """(H, M, R_m) of the sent directions D: c = H (x − x̃) + noise, M the signal part of c's covariance,
        R_m its noise given the state (projected W plus quantization)."""
        H = D.transpose(-1, -2) @ (Li @ self.C)
        M = H @ P @ H.transpose(-1, -2)
        delta = torch.diag_embed(self.mse[bits])
        return H, M, torch.eye(self.n_c, dtype=P.dtype) - M + delta

    def _plan(self, P, w, r):
        L, Li, D, lam = self._basis(P, w)
        bits = self._bits(lam, r)
        Ds = self._sent(D, bits)
        H, M, R_m = self._projection(P, Li, Ds, bits)
        LiT_D = Li.transpose(-1, -2) @ Ds
        prec = LiT_D @ torch.linalg.solve(R_m, LiT_D.transpose(-1, -2))
        # diag Ŵ: covariance of y − ŷ, L[I − D diag(1 − δ_r) Dᵀ]Lᵀ = S − (LD) diag(1 − δ_r) (LD)ᵀ, for the record.
        LD = L @ D
        w_hat = (L * L).sum(-1) - (LD * LD * (1.0 - self.mse[bits]).unsqueeze(-2)).sum(-1)
        P_post, gains = kf_info(P, [self.C], [prec], ["full"], [r > 0])
        return DPCMPlan(bits, L, Li, D, prec, w_hat, P_post, gains, kf_predict_cov(P_post, self.m))

    def coefficients(self, y, w, state, slot):
        p = slot.model
        nu = y - mv(self.C, state[0])
        return ((p.Li @ nu.unsqueeze(-1)).transpose(-1, -2) @ p.D).squeeze(-2), None

    def interpret(self, c_hat, w, r, state, slot):
        x, _, x_des = state
        p = slot.model
        over = outer_cell(c_hat, p.bits, self.steps) if self.flags_overload else None
        out = Decoded(mv(self.C, x) + mv(p.L, mv(p.D, c_hat)), p.w_hat, p.prec, overload=over)
        x_post = kf_update_mean(x, p.P_post, [self.C], [out], [r > 0], p.gains)
        u = lqr_control(x_post, x_des, self.m)
        return out, (kf_predict_mean(x_post, u, x_des, self.m), p.P_next, mv(self.m["A"], x_des)), None


class DPCMAlloc(BitRowWire, DPCM):
    """`dpcm-alloc` (L3), `dpcm-alloc-l1`, `dpcm-alloc-l2`: dpcm whose slot of N_z r bits is spent on its top
    n_c directions (`n_c`: min(n_y, n_x, 6 N_z), at L1 min(n_y, 6 N_z)), b_j bits each, by
    `quantize.allocate_bits` on the eigenvalues λ_j (what coefficient j removes from the level's error; the
    whitened coefficients are independent, so these add): N_z = 1 no longer means one number a slot.
    Directions without bits drop out of D in Λ; δ_r becomes diag δ_b; the wire is a bit row (`BitRowWire`)."""

    dir_cap = MAX_BITS

    def __init__(self, C: np.ndarray, n_z: int, plant: Plant, sigma0: float, mse_weight: float = 0.1,
                 level: str = "L3"):
        super().__init__(C, n_z, plant, sigma0, mse_weight, level)
        self.width = n_z * MAX_BITS

    @property
    def n_c(self) -> int:
        """Directions a slot may code: at most N_z·6 (the bits) and n_y; at L2 and L3 also n_x, the state's
        dimension (the level's weight G Θ̄ Gᵀ has rank n_x). L1 reconstructs y, noise and all, so each of
        the n_y whitened directions removes what it carries (λ = its share of S)."""
        cap = self.n_z * MAX_BITS
        return min(self.n_y, cap) if self.level == "L1" else min(self.n_y, self.plant.n_x, cap)

    def _basis(self, P, w):
        L, Li, D, lam = super()._basis(P, w)
        return L, Li, D.flip(-1), lam.flip(-1).clamp(min=0.0)  # strongest first

    def _bits(self, lam, r):
        """(B, n_c) bits per direction: N_z r split by the directions' weights. λ_j is what coefficient j removes
        from the weighted error when sent exactly, and (1 − δ_b) the share a b-bit quantizer keeps."""
        return allocate_bits(lam, self.n_z * r, 1.0 - self.mse)

    def _sent(self, D, bits):
        """D with the directions that get no bits zeroed: they measure nothing."""
        return D * (bits > 0).unsqueeze(-2)

    def rate_information(self, w, P):
        _, Li, D, lam = self._basis(P, w)
        J = [torch.zeros(P.shape[0], P.shape[-1], P.shape[-1], dtype=P.dtype)]
        for r in range(1, MAX_BITS + 1):
            bits = self._bits(lam, torch.full((P.shape[0],), r))
            H, _, R_m = self._projection(P, Li, self._sent(D, bits), bits)
            J.append(H.transpose(-1, -2) @ torch.linalg.solve(R_m, H))
        return torch.stack(J)
