"""Kalman-aided learned codecs (`kgru-l*`, `kae-l*`): a small network that adds to a classical code.

The skip path is a classical predictive codec (`linear.PredictiveCodec`: sdp-dpcm(-l2), dpcm(-alloc)),
which keeps everything that makes it stable: a local Kalman filter on the raw y at the
sensor, a replica of the decoder at the encoder, and a decoder that hands the fusion the
exact information of the codeword ((M, b) for sdp-dpcm, a rank-N_z precision for dpcm),
never an N_y-dimensional ŷ with made-up diagonal noise. The network changes two numbers
per coefficient and slot:

  encoder  c' = c + step · tanh(f_enc(c, bits, W; h_enc))    which cell is sent
  decoder  ĉ' = ĉ + step · tanh(f_dec(ĉ, bits, W; h_dec))    where in the cell the value is put

(step: the coefficient's quantizer step, 0 where it gets no bits). Both heads start at zero,
so an untrained codec is its skip path bit for bit, and a correction never moves a value by
more than one cell. A per-rate gate (`active[r]`, set by training from held-out episodes)
switches the corrections off at the rates where they do not beat the skip path; there the
codec is its skip path bit for bit too. The covariances the decoder reports stay the classical ones (they depend
on W_t and the rates only, not on data or weights): the quantizer's average error δ_b.
`kgru` puts a GRU in both networks (memory of past codewords), `kae` does without; a kgru's memory term
starts at zero, so one started from a trained kae (`train codec --init`) is that kae bit for bit.

On the wire q = [the skip path's codeword, a zero-valued straight-through carrier]: `pack`
drops the carrier, so the bytes are exactly the skip path's bit layout, and the carrier only
lets training's gradient reach the encoder.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from scc_net.core.codec import Codec

from scc_net.codecs.linear import PredictiveCodec, Replica, Slot, replayed
from scc_net.codecs.learned import mlp
from scc_net.core.quantize import ste_index
from scc_net.core.scenario import MAX_BITS

SIZES = {"small": 64, "paper": 512}  # hidden width
C_CLIP = 8.0  # the networks see coefficients clipped to ±8 (unit variance when the loop holds)


MEMORY = ("beside", "path")  # where kgru's GRU sits: beside the body (kae's layout plus memory), or after it


class Corrector(nn.Module):
    """[value, bits, log W] (+ GRU memory) -> a bounded shift of each coefficient, in steps; zero at init.

    memory "beside": shift = step · tanh(head(f) + mem(h)), f the body's features, h = GRU(f, h): kae's
    network plus a zero-initialised memory term, so a kgru loaded with a kae's weights is that kae bit for
    bit and training adds memory to it. "path" (a fresh kgru's, and the shipped paper-single kgru-l3's and
    paper-multi kgru's): the head reads the GRU's state alone, h = GRU(f, h), shift = step · tanh(head(h))."""

    def __init__(self, n_z: int, hidden: int, recurrent: bool, memory: str = "path"):
        super().__init__()
        if memory not in MEMORY:
            raise ValueError(f"memory: expected one of {', '.join(MEMORY)}, got {memory!r}")
        self.body = mlp(2 * n_z + 1, (hidden, hidden))
        self.gru = nn.GRUCell(hidden, hidden) if recurrent else None
        self.head = nn.Linear(hidden, n_z)
        self.mem = nn.Linear(hidden, n_z) if recurrent and memory == "beside" else None
        for layer in (self.head, self.mem):
            if layer is not None:
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
        self.hidden = hidden if recurrent else 0

    def forward(self, v: torch.Tensor, bits: torch.Tensor, w: torch.Tensor, step: torch.Tensor,
                h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.body(torch.cat([v.clamp(-C_CLIP, C_CLIP), bits.to(v.dtype) / MAX_BITS,
                                 torch.log(w[:, :1]) / 4.0], -1))
        if self.gru is None:
            return step * torch.tanh(self.head(f)), h
        h = self.gru(f, h)
        out = self.head(h) if self.mem is None else self.head(f) + self.mem(h)
        return step * torch.tanh(out), h


class KalmanAided(nn.Module, Codec):
    """A learned correction on top of a classical predictive codec (`base`), for one sensor."""

    def __init__(self, base: PredictiveCodec, size: str = "small", recurrent: bool = True, memory: str = "path"):
        nn.Module.__init__(self)
        Codec.__init__(self, base.n_y, base.n_z)
        if size not in SIZES:
            raise ValueError(f"size: expected one of {', '.join(SIZES)}, got {size!r}")
        self.base, self.size, self.recurrent = base, size, recurrent
        self.n_c = base.n_c  # coefficients a slot: N_z, or dpcm-alloc's directions
        self.enc_net = Corrector(self.n_c, SIZES[size], recurrent, memory)
        self.dec_net = Corrector(self.n_c, SIZES[size], recurrent, memory)
        self.register_buffer("active", torch.ones(MAX_BITS + 1, dtype=torch.bool))  # r -> corrections on
        self.double()
        self.replica: Replica | None = None

    def init_state(self, x0):
        be, bd = self.base.init_state(x0)
        h = x0.new_zeros(x0.shape[0], self.dec_net.hidden)
        return (be, h, h), (bd, h)

    def _reconstruct(self, idx: torch.Tensor, slot: Slot, w: torch.Tensor, r: torch.Tensor, h: torch.Tensor):
        c_hat = self.base.reconstruct(idx, slot)
        shift, h = self.dec_net(c_hat, slot.bits, w, self.base.steps[slot.bits], h)
        return c_hat + self._gate(shift, r), h

    def _gate(self, shift: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """The correction where the rate's gate is on, exactly 0 (the skip path) where it is off."""
        return torch.where(self.active[r].unsqueeze(-1), shift, torch.zeros_like(shift))

    def encode(self, y, w, r, state):
        be, h_enc, h_dec = state
        base = self.base
        shared = base.shared(be)
        slot = base.prepare(w, r, shared)
        c, local = base.coefficients(y, w, be, slot)
        shift, h_enc = self.enc_net(c, slot.bits, w, base.steps[slot.bits], h_enc)
        c = c + self._gate(shift, r)
        hard = base.quantize(c, slot)
        carrier = ste_index(c, slot.bits, base.steps)
        c_hat, h_dec = self._reconstruct(hard + carrier, slot, w, r, h_dec)
        d, nxt, extra = base.interpret(c_hat, w, r, shared, slot)
        q = torch.cat([base.to_wire(hard, slot), carrier], -1)
        self.replica = Replica((shared, state[2]), w, r, q, d, (nxt, h_dec))
        return q, (base.advance_encoder(be, nxt, local, extra), h_enc, h_dec)

    def decode(self, q, w, r, state):
        hit = replayed(self, q, w, r, state)
        if hit is not None:
            return hit
        bd, h = state
        slot = self.base.prepare(w, r, bd)
        n = q.shape[-1] - self.n_c
        idx = self.base.from_wire(q[:, :n].detach(), slot) + q[:, n:]
        c_hat, h = self._reconstruct(idx, slot, w, r, h)
        d, nxt, _ = self.base.interpret(c_hat, w, r, bd, slot)
        return d, (nxt, h)

    def bits(self, r):
        return self.base.bits(r)

    def rate_information(self, w, P):
        """The skip path's: the decoder reports its covariances whatever the weights (module docstring)."""
        return self.base.rate_information(w, P)

    def pack(self, q, r):
        return self.base.pack(q[:, : -self.n_c], r)

    def unpack(self, data, r):
        return np.concatenate([self.base.unpack(data, r), np.zeros(self.n_c)])

    def silence(self):
        return torch.cat([self.base.silence(), torch.zeros(1, self.n_c, dtype=torch.float64)], -1)  # + carrier
