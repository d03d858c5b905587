"""The codec interface: what every codec, classical or learned, gives the simulator, the shim and fusion.

A codec for sensor s has an encoder
    (y, diag W, r, enc_state) -> (q, enc_state')
and a decoder
    (q, diag W, r, dec_state) -> (Decoded(ŷ, diag Ŵ[, Λ]), dec_state').
q holds N_z integer indices of r bits each (R = N_z r bits per slot, r in
0..6; r = 0 sends nothing and the Kalman filter skips the sensor). Indices
travel as float tensors of exact integers so that learned codecs can pass a
straight-through gradient; `pack`/`unpack` turn them into the bytes on the wire.
Both sides know W_t (the noise state is side information, as in the paper).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from scc_net.core.kalman import Decoded
from scc_net.core.quantize import pack_rows, unpack

State = Any


class Codec:
    """Base class: an r-bit-per-element codec with N_z latent elements."""

    always_sends = False  # True: sends every slot whatever r is (uc)
    prefix_decodable = False  # True: a truncated codeword still decodes (its leading elements)
    # With the scenario's downlink: "stateless" (nothing to change), "prior" (codes against the fusion's
    # prior, `prior_state`), None (cannot run with a downlink: refused by name).
    downlink: str | None = None

    def __init__(self, n_y: int, n_z: int):
        self.n_y, self.n_z = n_y, n_z

    def init_state(self, x0: torch.Tensor) -> tuple[State, State]:
        """(encoder state, decoder state) at the start of an episode with initial states x0 (B, n_x)."""
        return None, None

    def encode(self, y: torch.Tensor, w: torch.Tensor, r: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        raise NotImplementedError

    def decode(self, q: torch.Tensor, w: torch.Tensor, r: torch.Tensor, state: State) -> tuple[Decoded, State]:
        raise NotImplementedError

    def bits(self, r: torch.Tensor) -> torch.Tensor:
        """Payload bits per slot R = N_z r, (B,)."""
        return self.n_z * r

    def sent(self, r: torch.Tensor) -> torch.Tensor:
        return r > 0

    def pack(self, q: np.ndarray, r: np.ndarray) -> list[bytes]:
        return pack_rows(np.rint(q).astype(np.int64), r)

    def unpack(self, data: bytes, r: int) -> np.ndarray:
        return unpack(data, self.n_z, r).astype(np.float64)

    def silence(self) -> torch.Tensor:
        """The q (1, width) a decoder is handed when nothing usable arrived (with r = 0)."""
        return torch.zeros(1, self.n_z, dtype=torch.float64)

    def prior_state(self, x: torch.Tensor, P: torch.Tensor, x_des: torch.Tensor) -> tuple[State, State]:
        """(encoder, decoder) state that codes against the fusion's prior x̂_t|t-1, Σ_t|t-1 (downlink "prior")."""
        raise NotImplementedError

    def rate_information(self, w: torch.Tensor, P: torch.Tensor) -> torch.Tensor | None:
        """(MAX_BITS + 1, B, n_x, n_x): the Fisher information about x that r = 0..MAX_BITS bits of this code give,
        coded against the prior covariance P (B, n_x, n_x) with noise diag W (B, n_y). The greedy allocator scores
        bits with it; None: it models the code as dpcm's."""
        return None
