"""Learned codecs on the codec interface: the paper's GRU-AE and its AE baseline.

Encoder: MLP on [y, diag W, z_t-1] -> GRU -> linear to N_z -> tanh -> r-bit quantizer
(straight-through). Decoder: MLP on [z, diag W, R] -> GRU -> MLP to ŷ and diag Ŵ.
The AE is the same without the recurrent layer. Widths are a setting: `paper`
(512 / 2048 / 512, GRU 512, as published) or `small` (64 / 128 / 64, GRU 64).

Inputs are scaled by `y_scale` (the spread of y on uncompressed trajectories) and
log W, so one set of weights serves both noise regimes; everything runs in
float64 like the rest of the closed loop, so gradients reach the encoder from
the Kalman filter and the plant.
"""
from __future__ import annotations

import torch
from torch import nn

from scc_net.core.codec import Codec
from scc_net.core.kalman import Decoded
from scc_net.core.quantize import dequantize, ste_quantize
from scc_net.core.scenario import MAX_BITS

SIZES = {"small": ((64, 128, 64), 64, (128, 64)), "paper": ((512, 2048, 512), 512, (2048, 512))}


def mlp(n_in: int, widths: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in widths:
        layers += [nn.Linear(n_in, w), nn.ReLU()]
        n_in = w
    return nn.Sequential(*layers)


class LearnedCodec(nn.Module, Codec):
    """GRU-AE (recurrent=True) or AE (recurrent=False) for one sensor."""

    def __init__(self, n_y: int, n_z: int, size: str = "small", recurrent: bool = True, y_scale: float = 1.0,
                 learned_w: bool = True):
        nn.Module.__init__(self)
        Codec.__init__(self, n_y, n_z)
        if size not in SIZES:
            raise ValueError(f"size: expected one of {', '.join(SIZES)}, got {size!r}")
        enc_w, hid, dec_w = SIZES[size]
        # learned_w False (L1 codecs): the decoder's Ŵ head is not trained, so the filter gets the known W.
        self.size, self.recurrent, self.hidden, self.learned_w = size, recurrent, hid, learned_w
        self.register_buffer("y_scale", torch.tensor(float(y_scale), dtype=torch.float64))
        self.enc_in = mlp(2 * n_y + n_z, enc_w)
        self.enc_gru = nn.GRUCell(enc_w[-1], hid) if recurrent else None
        self.enc_out = nn.Linear(hid if recurrent else enc_w[-1], n_z)
        self.dec_in = mlp(n_z + n_y + 1, (hid,))
        self.dec_gru = nn.GRUCell(hid, hid) if recurrent else None
        self.dec_out = nn.Sequential(mlp(hid, dec_w), nn.Linear(dec_w[-1], 2 * n_y))
        self.double()

    def init_state(self, x0: torch.Tensor):
        B = x0.shape[0]
        h = x0.new_zeros(B, self.hidden)
        return (h, x0.new_zeros(B, self.n_z)), h

    def _features(self, w: torch.Tensor) -> torch.Tensor:
        return torch.log(w)

    def encode(self, y, w, r, state):
        h, z_prev = state
        f = self.enc_in(torch.cat([y / self.y_scale, self._features(w), z_prev], -1))
        if self.recurrent:
            f = h = self.enc_gru(f, h)
        q = ste_quantize(torch.tanh(self.enc_out(f)), r)
        # z_t-1 for the next slot is what the decoder got: the dequantized codeword (0 if nothing sent).
        return q, (h, dequantize(q, r))

    def decode(self, q, w, r, h):
        z = dequantize(q, r)
        R = (r.to(z.dtype) / MAX_BITS).unsqueeze(-1)  # R_t = N_z r, scaled to [0, 1]
        f = self.dec_in(torch.cat([z, self._features(w), R], -1))
        if self.recurrent:
            f = h = self.dec_gru(f, h)
        out = self.dec_out(f)
        y_hat = out[:, : self.n_y] * self.y_scale
        w_hat = nn.functional.softplus(out[:, self.n_y:]) * self.y_scale**2 + 1e-6 if self.learned_w else w
        return Decoded(y_hat, w_hat), h
