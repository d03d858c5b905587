"""The fusion centre, one slot at a time with B = 1: what the fusion service runs and `replay --verify` re-runs.

Per slot: `begin(t, bad, r)` with the noise state and grant, `receive(s, rx)` for
each sensor's link message (a delayed link's codeword belongs to an earlier slot
and is decoded with that slot's noise state and grant), `estimate()` to fuse
(the simulator's `fuse_window`), `end(u)` once the control is known. It never
sees the true state.
"""
from __future__ import annotations

import numpy as np
import torch

from scc_net.emulator import wire
from scc_net.core.codec import Codec
from scc_net.core.kalman import Decoded
from scc_net.core.plant import mv
from scc_net.core.scenario import Scenario
from scc_net.codecs.schemes import codecs_for
from scc_net.core.sim import Pending, System, advance_window, fuse_window, noise_variance

NOT_SENT = torch.tensor([False])
USABLE = (wire.RxStatus.ADMITTED, wire.RxStatus.TRUNCATED)


def received_rate(codec: Codec, cw: wire.Codeword, status: wire.RxStatus, granted: int) -> int | None:
    """Bits per element the decoder runs at, or None if nothing usable arrived."""
    if status not in USABLE:
        return None
    if codec.always_sends:
        return granted
    if codec.n_z == 0 or cw.bits % codec.n_z:
        return None
    return cw.bits // codec.n_z


def received(codec: Codec, cw: wire.Codeword, status: wire.RxStatus,
             granted: int) -> tuple[int | None, torch.Tensor, bool]:
    """(the rate the decoder runs at, None if nothing usable arrived; the q it is handed; whether the
    payload failed to unpack). The link acknowledges this rate to the sensor, so the shim calls it too."""
    rate = received_rate(codec, cw, status, granted)
    if rate is None or not codec.n_z:
        return rate, codec.silence(), False
    try:
        return rate, torch.as_tensor(codec.unpack(cw.payload, rate)).reshape(1, -1), False
    except ValueError:
        return None, codec.silence(), True


class FusionCentre:
    def __init__(self, scn: Scenario, scheme: str, x0: torch.Tensor, models: str | None = None):
        self.sys = System(scn, codecs_for(scheme, scn, models), budget=0.0)
        self.S = scn.S
        self.n_u = self.sys.m["K"].shape[0]
        self.dec = [c.init_state(x0)[1] for c in self.sys.codecs]
        self.x_prior = x0
        self.P_prior = scn.sigma0 * torch.eye(self.sys.plant.n_x, dtype=torch.float64).unsqueeze(0)
        self.x_des = self.sys.plant.x_des0(x0)
        self.window: tuple[Pending, ...] = ()
        self.var: dict[int, torch.Tensor] = {}  # by slot, for codewords that arrive late
        self.r: dict[int, np.ndarray] = {}
        self.undecodable = 0
        self.t = -1

    def _nothing(self, s: int) -> tuple[Decoded, torch.Tensor]:
        n_y = self.sys.codecs[s].n_y
        return Decoded(torch.zeros(1, n_y, dtype=torch.float64), torch.ones(1, n_y, dtype=torch.float64)), NOT_SENT

    def begin(self, t: int, bad: np.ndarray, r: np.ndarray) -> None:
        self.t = t
        if self.sys.scn.downlink:  # the codes run against this prior (the sensors' replicas reach the same)
            self.dec = [c.prior_state(self.x_prior, self.P_prior, self.x_des)[1] if c.downlink == "prior" else d
                        for c, d in zip(self.sys.codecs, self.dec)]
        self.var[t] = noise_variance(self.sys, torch.as_tensor(bad, dtype=torch.bool).unsqueeze(0))
        self.r[t] = np.asarray(r)
        self.current = Pending(*map(list, zip(*(self._nothing(s) for s in range(self.S)))), self.x_des)

    def receive(self, s: int, cw: wire.Codeword, status: wire.RxStatus) -> tuple[int, bool, np.ndarray] | None:
        """Decode one link message; (origin slot, usable, ŷ) or None if it delivers nothing."""
        if cw.slot == wire.NO_SLOT:
            return None
        codec, k = self.sys.codecs[s], cw.slot
        rate, q, bad = received(codec, cw, status, int(self.r[k][s]))
        self.undecodable += bad
        w = self.var[k][:, s : s + 1].expand(-1, codec.n_y)
        rt = torch.tensor([rate or 0])
        d, self.dec[s] = codec.decode(q, w, rt, self.dec[s])
        ok = codec.sent(rt) & torch.tensor([rate is not None])
        rec = self.current if k == self.t else self.window[k - self.t + len(self.window)]
        rec.meas[s], rec.sent[s] = d, ok
        return k, bool(ok), d.y_hat[0].numpy() if bool(ok) else np.zeros(codec.n_y)

    def estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x̂_t, Σ_t|t, which sensors counted this slot)."""
        x_hat, P, self._oldest = fuse_window(self.sys, self.x_prior, self.P_prior, self.window, self.current)
        return x_hat[0].numpy(), P[0].numpy(), np.array([float(m) for m in self.current.sent])

    def replay(self, downlink: bytes) -> None:
        """Run one slot from the fusion's `fusion/downlink` message: a sensor's replica, one slot behind it."""
        t, bad, r, u, rx = wire.decode_downlink(downlink, self.S, self.sys.m["G"].shape[1])
        self.begin(t, bad, r)
        for s, (cw, status) in enumerate(rx):
            self.receive(s, cw, status)
        self.estimate()
        self.end(u)

    def end(self, u: np.ndarray) -> None:
        u = torch.as_tensor(u, dtype=torch.float64).reshape(1, -1)
        self.x_prior, self.P_prior, self.window = advance_window(
            self.sys, self.x_prior, self.P_prior, self.window, self.current._replace(u=u), self._oldest)
        self.x_des = mv(self.sys.m["A"], self.x_des)
        for hist in (self.var, self.r):
            hist.pop(self.t - self.sys.D - 1, None)
