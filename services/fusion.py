"""Fusion centre: decodes every admitted codeword and runs the Kalman filter. Never sees the true state.

Per slot it waits for the noise state, the grant and one `link/rx/<s>` per
sensor, decodes what arrived (a dropped, lost or late codeword counts as nothing
sent; a delayed link's codeword belongs to an earlier slot and is decoded with
that slot's noise state and grant), fuses with the simulator's `fuse_window`,
publishes `fusion/estimate` (x̂_t, Σ_t|t, which sensors counted) and one
`fusion/decoded` (ŷ) per decoded codeword, then takes u_t from the controller. With the scenario's
downlink it then publishes `fusion/downlink`: all it took in the slot, from which each sensor's
replica of this fusion reaches the next prior, which the codes run against.

In realtime every wait ends with the slot (the grant's a slot later, as the shim's):
a noise state not in time counts as good, a grant as r = 0, a link message as
nothing sent and a control as u = 0 (the plant coasts).
"""
from __future__ import annotations

import numpy as np
import torch

from scc_net import wire
from scc_net.fusion import FusionCentre
from scc_net.sim import downlink_bits
from scc_net.service import Context, serve, warm_up


def missed(t: int, s: int, delay: int) -> tuple[wire.Codeword, wire.RxStatus, int]:
    """A link message not in time, taken as the shim's own notice of a missed deadline for what was due."""
    return wire.Codeword(t - delay if t >= delay else wire.NO_SLOT, s, 0, b""), wire.RxStatus.DEADLINE, t


def setup(ctx: Context):
    spec, scn, node = ctx.spec, ctx.scn, ctx.node
    fc = FusionCentre(scn, spec.scheme, ctx.x0(), spec.models)
    for c in fc.sys.codecs:
        warm_up(c, ctx.x0())
    noise_in, grants, controls = ctx.inbox("plant/noise"), ctx.inbox("rate/grant"), ctx.inbox("controller/u")
    rx = [ctx.inbox(f"link/rx/{s}") for s in range(scn.S)]

    async def run() -> None:
        down = 0.0  # downlink bits sent (scenario downlink)
        for t in range(spec.slots):
            end = ctx.tick(t + 1) if ctx.realtime else None
            got = await noise_in.get(t, end)
            bad = wire.decode_flags(got[0], wire.T.NOISE)[1] if got else np.zeros(scn.S)
            got = await grants.get(t, ctx.grant_deadline(t))
            r = wire.decode_grant(got[0], scn.S)[1] if got else np.zeros(scn.S, dtype=np.int64)
            fc.begin(t, bad, r)
            took = []
            for s in range(scn.S):
                got = await rx[s].get(t, end)
                cw, status, _ = wire.decode_rx(got[0]) if got else missed(t, s, scn.sensors[s].link.delay)
                took.append((cw, status))
                got = fc.receive(s, cw, status)
                if got is not None:
                    k, ok, y_hat = got
                    node.put("fusion/decoded", wire.encode_floats(wire.T.DECODED, k, np.array([s, float(ok)]), y_hat))
            x_hat, P, flags = fc.estimate()
            node.put("fusion/estimate", wire.encode_floats(wire.T.ESTIMATE, t, x_hat, P, flags))
            got = await controls.get(t, end)
            u = wire.decode_floats(got[0], wire.T.CONTROL, 2)[1] if got else np.zeros(2)
            fc.end(u)
            if scn.downlink:
                node.put("fusion/downlink", wire.encode_downlink(t, bad, r, u, took))
                bits = torch.tensor([[cw.bits for cw, _ in took]])
                down += float(downlink_bits(bits, torch.as_tensor(flags > 0).unsqueeze(0))[0])
        stats = {"undecodable": fc.undecodable, **({"downlink_bits": down} if scn.downlink else {})}
        node.put("fusion/stats", wire.encode_json(spec.slots, stats))

    return run

if __name__ == "__main__":
    serve("fusion", setup)
