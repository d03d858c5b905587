"""Fusion centre: decodes every admitted codeword and runs the Kalman filter. Never sees the true state.

Per slot it waits for the noise state, the grant and one `link/rx/<s>` per
sensor, decodes (a dropped, lost or late codeword counts as nothing sent),
fuses, publishes `fusion/estimate` (x̂_t, Σ_t|t, sent flags, ŷ per sensor), then
takes u_t from the controller to predict the next slot.
"""
from __future__ import annotations

import numpy as np
import torch

from scc_net import wire
from scc_net.kalman import kf_predict
from scc_net.schemes import codecs_for
from scc_net.service import Context, as_batch, serve, warm_up
from scc_net.sim import System, fuse, noise_variance


def received_rate(codec, cw: wire.Codeword, status: wire.RxStatus, granted: int) -> int | None:
    """Bits per element the decoder runs at, or None if nothing usable arrived."""
    if status not in (wire.RxStatus.ADMITTED, wire.RxStatus.TRUNCATED):
        return None
    if codec.always_sends:
        return granted
    if codec.n_z == 0 or cw.bits % codec.n_z:
        return None
    return cw.bits // codec.n_z


def setup(ctx: Context):
    spec, scn, node = ctx.spec, ctx.scn, ctx.node
    sys_ = System(scn, codecs_for(spec.scheme, scn), budget=0.0)
    for c in sys_.codecs:
        warm_up(c, ctx.x0())
    noise_in, grants, controls = ctx.inbox("plant/noise"), ctx.inbox("rate/grant"), ctx.inbox("controller/u")
    rx = [ctx.inbox(f"link/rx/{s}") for s in range(scn.S)]

    async def run() -> None:
        x0 = ctx.x0()
        dec = [c.init_state(x0)[1] for c in sys_.codecs]
        x_prior, P_prior = x0, scn.sigma0 * torch.eye(8, dtype=torch.float64).unsqueeze(0)
        x_des = x0.clone()
        undecodable = 0
        for t in range(spec.slots):
            bad = torch.as_tensor(wire.decode_flags((await noise_in.get(t))[0], wire.T.NOISE)[1]).unsqueeze(0)
            r = wire.decode_grant((await grants.get(t))[0], scn.S)[1]
            var = noise_variance(sys_, bad)
            meas, sent, y_hat = [], [], []
            for s, codec in enumerate(sys_.codecs):
                cw, status = wire.decode_rx((await rx[s].get(t))[0])
                rate = received_rate(codec, cw, status, int(r[s]))
                q = torch.zeros(1, codec.n_z, dtype=torch.float64)
                if rate is not None:
                    try:
                        q = as_batch(codec.unpack(cw.payload, rate)) if codec.n_z else q
                    except ValueError:
                        rate, undecodable = None, undecodable + 1
                w = var[:, s : s + 1].expand(-1, codec.n_y)
                rt = torch.tensor([rate or 0])
                d, dec[s] = codec.decode(q, w, rt, dec[s])
                ok = codec.sent(rt) & torch.tensor([rate is not None])
                meas.append(d), sent.append(ok)
                y_hat.append(d.y_hat[0].numpy() if bool(ok) else np.zeros(codec.n_y))
            x_hat, P = fuse(sys_, x_prior, P_prior, meas, sent)
            flags = np.array([float(m) for m in sent])
            node.put("fusion/estimate", wire.encode_floats(wire.T.ESTIMATE, t, x_hat[0].numpy(), P[0].numpy(), flags,
                                                           *y_hat))
            u = as_batch(wire.decode_floats((await controls.get(t))[0], wire.T.CONTROL, 2)[1])
            x_prior, P_prior = kf_predict(x_hat, P, u, x_des, sys_.m)
            x_des = x_des @ sys_.m["A"].T
        node.put("fusion/stats", wire.encode_json(spec.slots, {"undecodable": undecodable}))

    return run


if __name__ == "__main__":
    serve("fusion", setup)
