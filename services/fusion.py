"""Fusion centre: decodes every admitted codeword and runs the Kalman filter. Never sees the true state.

Per slot it waits for the noise state, the grant and one `link/rx/<s>` per
sensor, decodes what arrived (a dropped, lost or late codeword counts as nothing
sent; a delayed link's codeword belongs to an earlier slot and is decoded with
that slot's noise state and grant), fuses with the simulator's `fuse_window`,
publishes `fusion/estimate` (x̂_t, Σ_t|t, which sensors counted) and one
`fusion/decoded` (ŷ) per decoded codeword, then takes u_t from the controller.
"""
from __future__ import annotations

import numpy as np
import torch

from scc_net import wire
from scc_net.plant import mv
from scc_net.kalman import Decoded
from scc_net.schemes import codecs_for
from scc_net.service import Context, as_batch, serve, warm_up
from scc_net.sim import Pending, System, advance_window, fuse_window, noise_variance

NOT_SENT = torch.tensor([False])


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

    def nothing(s: int) -> tuple[Decoded, torch.Tensor]:
        n_y = sys_.codecs[s].n_y
        return Decoded(torch.zeros(1, n_y, dtype=torch.float64), torch.ones(1, n_y, dtype=torch.float64)), NOT_SENT

    async def run() -> None:
        x0 = ctx.x0()
        dec = [c.init_state(x0)[1] for c in sys_.codecs]
        x_prior, P_prior = x0, scn.sigma0 * torch.eye(8, dtype=torch.float64).unsqueeze(0)
        x_des = x0.clone()
        window: tuple[Pending, ...] = ()
        var_hist, r_hist = {}, {}  # by slot, for codewords that arrive late
        undecodable = 0
        for t in range(spec.slots):
            bad = torch.as_tensor(wire.decode_flags((await noise_in.get(t))[0], wire.T.NOISE)[1]).unsqueeze(0)
            var_hist[t] = noise_variance(sys_, bad)
            r_hist[t] = wire.decode_grant((await grants.get(t))[0], scn.S)[1]
            current = Pending(*map(list, zip(*(nothing(s) for s in range(scn.S)))), x_des)
            for s, codec in enumerate(sys_.codecs):
                cw, status, _ = wire.decode_rx((await rx[s].get(t))[0])
                if cw.slot == wire.NO_SLOT:
                    continue
                k = cw.slot
                rate = received_rate(codec, cw, status, int(r_hist[k][s]))
                q = torch.zeros(1, codec.n_z, dtype=torch.float64)
                if rate is not None and codec.n_z:
                    try:
                        q = as_batch(codec.unpack(cw.payload, rate))
                    except ValueError:
                        rate, undecodable = None, undecodable + 1
                w = var_hist[k][:, s : s + 1].expand(-1, codec.n_y)
                rt = torch.tensor([rate or 0])
                d, dec[s] = codec.decode(q, w, rt, dec[s])
                ok = codec.sent(rt) & torch.tensor([rate is not None])
                rec = current if k == t else window[k - t + len(window)]
                rec.meas[s], rec.sent[s] = d, ok
                y_hat = d.y_hat[0].numpy() if bool(ok) else np.zeros(codec.n_y)
                node.put("fusion/decoded", wire.encode_floats(wire.T.DECODED, k, np.array([s, float(ok)]), y_hat))
            x_hat, P, oldest = fuse_window(sys_, x_prior, P_prior, window, current)
            flags = np.array([float(m) for m in current.sent])
            node.put("fusion/estimate", wire.encode_floats(wire.T.ESTIMATE, t, x_hat[0].numpy(), P[0].numpy(), flags))
            u = as_batch(wire.decode_floats((await controls.get(t))[0], wire.T.CONTROL, 2)[1])
            x_prior, P_prior, window = advance_window(sys_, x_prior, P_prior, window, current._replace(u=u), oldest)
            x_des = mv(sys_.m["A"], x_des)
            var_hist.pop(t - sys_.D - 1, None), r_hist.pop(t - sys_.D - 1, None)
        node.put("fusion/stats", wire.encode_json(spec.slots, {"undecodable": undecodable}))

    return run

if __name__ == "__main__":
    serve("fusion", setup)
