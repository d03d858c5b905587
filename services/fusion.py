"""Fusion centre: decodes every admitted codeword and runs the Kalman filter. Never sees the true state.

Per slot it takes the noise state, the grant and one `link/rx/<s>` per sensor, decodes what arrived (a
dropped, lost or late codeword counts as nothing sent; a delayed link's codeword belongs to an earlier slot
and is decoded with that slot's noise state and grant), fuses with the simulator's `fuse_window`, publishes
`fusion/estimate` (x̂_t, Σ_t|t, which sensors counted) and one `fusion/decoded` (ŷ) per decoded codeword,
then predicts with the control the plant applied (`plant/applied`). With the scenario's downlink it then
publishes `fusion/downlink`: all it took in the slot, from which each sensor's replica of this fusion
reaches the next prior, which the codes run against.

Its decoders must see every codeword the link delivered, in order: the link has told each sensor's
encoder at what rate its decoder decodes it, and an encoder and decoder that part there stay apart for
the rest of the run. So the fusion never gives up on a `link/rx`, a noise state or an applied control,
however late: one it missed (its session lapsed while it was stopped) it asks for again
(`service.Inbox.need`). In realtime a late fusion is late: its estimates after a stall come after their
slots' ends, the controller skips them (the plant coasts), and the fusion catches up as fast as the
backlog decodes. Only a grant it waits for to the end of the next slot, then takes as r = 0 (it only sets
the rate of codecs that always send, which keep no state), and says so in `fusion/inputs`, for
`replay --verify`. `fusion/stats` counts the slots it estimated late.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from scc_net.emulator import wire
from scc_net.emulator.messages import Control, Decoded, Estimate, Grant, Noise
from scc_net.emulator.fusion import FusionCentre
from scc_net.core.sim import downlink_bits
from scc_net.emulator.service import Context, needed_together, serve, warm_up


def setup(ctx: Context):
    spec, scn, node = ctx.spec, ctx.scn, ctx.node
    fc = FusionCentre(scn, spec.scheme, ctx.x0(), spec.models)
    for c in fc.sys.codecs:
        warm_up(c, ctx.x0())
    noise_in, grants, applied = ctx.inbox("plant/noise"), ctx.inbox("rate/grant"), ctx.inbox("plant/applied")
    rx = [ctx.inbox(f"link/rx/{s}") for s in range(scn.S)]
    needed_together(noise_in, applied, *rx)
    wait = ctx.need_timeout

    async def run() -> None:
        down = 0.0  # downlink bits sent (scenario downlink)
        late, behind = 0, 0.0  # slots estimated after their end; the most seconds behind
        for t in range(spec.slots):
            bad = Noise.decode((await noise_in.need(t, wait))[0], ctx.sizes).bad
            got = await grants.get(t, ctx.grant_deadline(t), late_ok=True)
            if got is None:
                r = np.zeros(scn.S, dtype=np.int64)
                node.put("fusion/inputs", wire.encode_json(t, {"grant": False}))
            else:
                r = Grant.decode(got[0], ctx.sizes).r
            fc.begin(t, bad, r)
            took = []
            for s in range(scn.S):
                cw, status, _ = wire.decode_rx((await rx[s].need(t, wait))[0])
                took.append((cw, status))
                got = fc.receive(s, cw, status)
                if got is not None:
                    k, ok, y_hat = got
                    node.put("fusion/decoded", Decoded(k, s, bool(ok), y_hat).encode())
            x_hat, P, flags = fc.estimate()
            node.put("fusion/estimate", Estimate(t, x_hat, P, flags).encode())
            if ctx.realtime and (over := time.time() - ctx.tick(t + 1)) > 0:
                late, behind = late + 1, max(behind, over)
            u = Control.decode((await applied.need(t, wait))[0], ctx.sizes).u
            fc.end(u)
            if scn.downlink:
                node.put("fusion/downlink", wire.encode_downlink(t, bad, r, u, took))
                bits = torch.tensor([[cw.bits for cw, _ in took]])
                down += float(downlink_bits(bits, torch.as_tensor(flags > 0).unsqueeze(0))[0])
        stats = {"undecodable": fc.undecodable, "late_slots": late, "max_behind_s": round(behind, 3),
                 "asked_again": sum(q.asked for q in (noise_in, applied, *rx)),
                 **({"downlink_bits": down} if scn.downlink else {})}
        node.put("fusion/stats", wire.encode_json(spec.slots, stats))

    return run

if __name__ == "__main__":
    serve("fusion", setup)
