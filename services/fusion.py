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

from scc_net import wire
from scc_net.fusion import FusionCentre
from scc_net.service import Context, serve, warm_up


def setup(ctx: Context):
    spec, scn, node = ctx.spec, ctx.scn, ctx.node
    fc = FusionCentre(scn, spec.scheme, ctx.x0(), spec.models)
    for c in fc.sys.codecs:
        warm_up(c, ctx.x0())
    noise_in, grants, controls = ctx.inbox("plant/noise"), ctx.inbox("rate/grant"), ctx.inbox("controller/u")
    rx = [ctx.inbox(f"link/rx/{s}") for s in range(scn.S)]

    async def run() -> None:
        for t in range(spec.slots):
            bad = wire.decode_flags((await noise_in.get(t))[0], wire.T.NOISE)[1]
            fc.begin(t, bad, wire.decode_grant((await grants.get(t))[0], scn.S)[1])
            for s in range(scn.S):
                cw, status, _ = wire.decode_rx((await rx[s].get(t))[0])
                got = fc.receive(s, cw, status)
                if got is not None:
                    k, ok, y_hat = got
                    node.put("fusion/decoded", wire.encode_floats(wire.T.DECODED, k, np.array([s, float(ok)]), y_hat))
            x_hat, P, flags = fc.estimate()
            node.put("fusion/estimate", wire.encode_floats(wire.T.ESTIMATE, t, x_hat, P, flags))
            fc.end(wire.decode_floats((await controls.get(t))[0], wire.T.CONTROL, 2)[1])
        node.put("fusion/stats", wire.encode_json(spec.slots, {"undecodable": fc.undecodable}))

    return run

if __name__ == "__main__":
    serve("fusion", setup)
