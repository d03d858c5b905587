"""Scalar quantizers and bit-exact codeword packing.

Two quantizers, both with 2^r levels per latent element and integer indices:
- `ste_quantize`/`dequantize` on [-1, 1] for learned codecs, with a
  straight-through gradient (the index tensor carries d index / d z̃ = 1);
- `gauss_quantize`/`gauss_dequantize`, the uniform quantizer with the step that
  minimizes the MSE of a unit Gaussian (Max 1960), for classical codecs.

Codewords pack the indices MSB first, element after element, zero padded to
whole bytes; `unpack` is the exact inverse.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from scipy import optimize, stats

# ---------------------------------------------------------------- learned: [-1, 1]


def ste_quantize(z: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Index in 0..2^r-1 of z ∈ [-1, 1] (float tensor of exact integers), straight-through.

    r: (B,) bits per element; rows with r = 0 give index 0 (nothing is sent).
    """
    levels = (torch.pow(2.0, r.to(z.dtype)) - 1.0).unsqueeze(-1)  # (B, 1)
    cont = (z.clamp(-1.0, 1.0) + 1.0) * 0.5 * levels
    return cont + (torch.round(cont) - cont).detach()


def dequantize(q: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Inverse of `ste_quantize` on the grid: index -> value in [-1, 1] (0 where r = 0)."""
    levels = (torch.pow(2.0, r.to(q.dtype)) - 1.0).unsqueeze(-1)
    return torch.where(levels > 0, 2.0 * q / levels.clamp(min=1.0) - 1.0, torch.zeros_like(q))


# ---------------------------------------------------------------- classical: unit Gaussian


def _uniform_mse(step: float, levels: int) -> float:
    """MSE of a midrise uniform quantizer with `levels` cells on N(0, 1)."""
    edges = (np.arange(1, levels) - levels / 2) * step
    cells = np.concatenate([[-np.inf], edges, [np.inf]])
    recon = (np.arange(levels) - levels / 2 + 0.5) * step
    a, b = cells[:-1], cells[1:]
    # E[(X - c)^2; a < X < b] for the standard normal, in closed form.
    Pa, Pb = stats.norm.cdf(a), stats.norm.cdf(b)
    pa, pb = stats.norm.pdf(a), stats.norm.pdf(b)
    ta = np.where(np.isfinite(a), a, 0.0) * pa  # x φ(x) -> 0 at ±inf
    tb = np.where(np.isfinite(b), b, 0.0) * pb
    m2 = (Pb - Pa) + ta - tb  # ∫ x² φ
    m1 = pa - pb  # ∫ x φ
    return float(np.sum(m2 - 2 * recon * m1 + recon**2 * (Pb - Pa)))


@lru_cache(maxsize=None)
def gauss_step(r: int) -> tuple[float, float]:
    """(step, MSE) of the MSE-optimal uniform quantizer with 2^r levels for N(0, 1)."""
    if r < 1:
        return float("inf"), 1.0
    levels = 2**r
    res = optimize.minimize_scalar(lambda s: _uniform_mse(s, levels), bounds=(1e-3, 4.0), method="bounded",
                                   options={"xatol": 1e-10})
    return float(res.x), float(res.fun)


def gauss_tables(max_bits: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Steps and MSEs indexed by r = 0..max_bits (r = 0: nothing sent, MSE 1)."""
    rows = [gauss_step(r) for r in range(max_bits + 1)]
    steps = torch.tensor([s if np.isfinite(s) else 0.0 for s, _ in rows], dtype=torch.float64)
    return steps, torch.tensor([m for _, m in rows], dtype=torch.float64)


def midrise_quantize(c: torch.Tensor, bits: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """Index in 0..2^b-1 of each element of c under the midrise uniform quantizer with step steps[b],
    b = bits (same shape as c; index 0 where b = 0). No gradient: see `ste_index` for training."""
    half = torch.pow(2.0, bits.to(c.dtype) - 1.0)
    q = torch.floor(c / steps[bits].clamp(min=1e-300)) + half
    q = torch.minimum(torch.maximum(q, torch.zeros_like(q)), 2.0 * half - 1.0)
    return torch.where(bits > 0, q, torch.zeros_like(q)).detach()


def midrise_reconstruct(q: torch.Tensor, bits: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """The cell midpoint of index q (0 where b = 0); q may carry a straight-through gradient."""
    half = torch.pow(2.0, bits.to(q.dtype) - 1.0)
    return torch.where(bits > 0, (q - half + 0.5) * steps[bits], torch.zeros_like(q))


def outer_cell(c_hat: torch.Tensor, bits: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """(B,) whether any reconstructed element of a row is the midpoint of an outer cell (|ĉ| = (2^(b−1) − ½)
    step_b): the quantizer may have overloaded there. From b = 2 on: at one bit both cells are outer ones and
    say nothing of an overload."""
    half = torch.pow(2.0, bits.to(c_hat.dtype) - 1.0)
    return ((c_hat.abs() >= (half - 0.5) * steps[bits] * (1 - 1e-12)) & (bits > 1)).any(-1)


def ste_index(c: torch.Tensor, bits: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """The zero-valued straight-through carrier of `midrise_quantize`: d index / d c = 1 / step (0 where b = 0).
    Adding it to the hard index changes no bit and lets gradients reach the encoder."""
    cont = torch.where(bits > 0, c / steps[bits].clamp(min=1e-300), torch.zeros_like(c))
    return cont - cont.detach()


def gauss_quantize(c: torch.Tensor, r: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """`midrise_quantize` with r (B,) bits for every element of a row."""
    return midrise_quantize(c, r.unsqueeze(-1).expand_as(c), steps)


def gauss_dequantize(q: torch.Tensor, r: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    return midrise_reconstruct(q, r.unsqueeze(-1).expand_as(q), steps)


# ---------------------------------------------------------------- packing


def n_bytes(n_bits: int) -> int:
    return (n_bits + 7) // 8


def pack(q: np.ndarray, r: int) -> bytes:
    """n_z indices of r bits each -> ceil(n_z r / 8) bytes, MSB first, zero padding."""
    q = np.asarray(q, dtype=np.int64).reshape(-1)
    if r == 0:
        return b""
    if q.min(initial=0) < 0 or q.max(initial=0) >= 1 << r:
        raise ValueError(f"codeword index out of range for r = {r}: {q.tolist()}")
    bits = ((q[:, None] >> np.arange(r - 1, -1, -1)) & 1).astype(np.uint8).reshape(-1)
    return np.packbits(bits).tobytes()


def pack_rows(q: np.ndarray, r: np.ndarray) -> list[bytes]:
    """`pack` for each row of q (B, n_z) with its own r (B,), vectorized per distinct r."""
    out: list[bytes] = [b""] * q.shape[0]
    q = q.astype(np.int64)
    for rv in np.unique(r):
        rv = int(rv)
        if rv == 0:
            continue
        idx = np.nonzero(r == rv)[0]
        bits = ((q[idx, :, None] >> np.arange(rv - 1, -1, -1)) & 1).astype(np.uint8).reshape(len(idx), -1)
        packed = np.packbits(bits, axis=1)
        for i, row in zip(idx, packed):
            out[i] = row.tobytes()
    return out


def unpack(data: bytes, n_z: int, r: int) -> np.ndarray:
    """Inverse of `pack`; rejects a wrong length or non-zero padding."""
    n_bits = n_z * r
    if len(data) != n_bytes(n_bits):
        raise ValueError(f"codeword of {len(data)} bytes, expected {n_bytes(n_bits)} for {n_z} x {r} bits")
    if r == 0:
        return np.zeros(n_z, dtype=np.int64)
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8))
    if bits[n_bits:].any():
        raise ValueError("codeword padding bits are not zero")
    b = bits[:n_bits].reshape(n_z, r).astype(np.int64)
    return (b << np.arange(r - 1, -1, -1)).sum(axis=1)


# ---------------------------------------------------------------- bit rows: directions of varying bits


def _bit_slots(bits: torch.Tensor, width: int, cap: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, J, cap) row position of bit k of direction j (clamped into the row), whether that bit exists
    (k < bits_j), and its shift (bits_j − 1 − k, MSB first): the layout both `to_bit_row` and `from_bit_row` read."""
    k = torch.arange(cap)
    b = bits.unsqueeze(-1)
    pos = ((torch.cumsum(bits, -1) - bits).unsqueeze(-1) + k).clamp(max=width - 1)
    return pos.reshape(bits.shape[0], -1), k < b, (b - 1 - k).clamp(min=0)


def to_bit_row(idx: torch.Tensor, bits: torch.Tensor, width: int, cap: int) -> torch.Tensor:
    """(B, J) indices of bits (B, J) each (at most `cap`) -> the (B, width) 0/1 row (float64) that holds them
    one after another, MSB first, zero padded: the wire of a code whose directions get different bits."""
    pos, valid, shift = _bit_slots(bits, width, cap)
    bit = (idx.long().unsqueeze(-1) >> shift) & 1
    row = torch.zeros(idx.shape[0], width, dtype=torch.int64)
    row.scatter_add_(1, pos, torch.where(valid, bit, 0).reshape(pos.shape))
    return row.to(torch.float64)


def from_bit_row(q: torch.Tensor, bits: torch.Tensor, cap: int) -> torch.Tensor:
    """Inverse of `to_bit_row`: the (B, J) indices (float64) of a (B, width) bit row."""
    pos, valid, shift = _bit_slots(bits, q.shape[1], cap)
    bit = q.long().gather(1, pos).reshape(valid.shape)
    return torch.where(valid, bit << shift, 0).sum(-1).to(torch.float64)


def pack_bit_rows(q: np.ndarray, n_bits: np.ndarray) -> list[bytes]:
    """Each bit row's first n_bits bits -> bytes, MSB first, zero padded."""
    rows = np.rint(q).astype(np.uint8)
    return [np.packbits(row[:k]).tobytes() for row, k in zip(rows, np.asarray(n_bits))]


def unpack_bit_row(data: bytes, n_bits: int, width: int) -> np.ndarray:
    """Inverse of `pack_bit_rows` for one row, back to its full width; rejects a wrong length or non-zero padding."""
    bits = unpack(data, n_bits, 1).astype(np.float64)
    return np.concatenate([bits[:n_bits], np.zeros(width - n_bits)])


def allocate_bits(lam: torch.Tensor, total: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    """(B, J) integer bits per direction, summing to min(total, J·cap): each bit to the direction where it adds
    most to Σ_j λ_j g(b_j) (g concave: the greedy choice is optimal). lam (B, J) ≥ 0, total (B,), gain (cap + 1,),
    g(0) = 0. Ties go to the lower direction, then the lower bit: both ends of a code get the same split."""
    B, J = lam.shape
    cap = gain.shape[0] - 1
    marginal = (lam.unsqueeze(-1) * (gain[1:] - gain[:-1])).reshape(B, -1)  # (B, J·cap), j major
    order = torch.argsort(marginal, dim=-1, descending=True, stable=True)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(J * cap).expand(B, -1))
    return (rank < total.unsqueeze(-1)).reshape(B, J, cap).sum(-1)
