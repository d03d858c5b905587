"""Sensor service (one process per sensor): encodes y_t^s under the granted bits, publishes the codeword.

Fault injection for tests and what-if runs (`faults` in the run spec):
`garbage` sends random bytes, `over-budget` declares and sends 8 bits more than
granted, `slow:SECONDS` sleeps before every send.

In realtime a slot whose observation or grant has not come by the codeword's
deadline is skipped (nothing sent, the shim counts a deadline miss), so a sensor
that was stopped or cut off resumes with the current slot instead of waiting
forever for messages that were never delivered to it.
"""
from __future__ import annotations

import asyncio

import numpy as np
import torch

from scc_net import wire
from scc_net.rng import stream
from scc_net.schemes import codec_for
from scc_net.service import Context, as_batch, serve, warm_up


def setup(ctx: Context):
    spec, scn, s = ctx.spec, ctx.scn, ctx.sensor
    codec = codec_for(spec.scheme, scn, s, spec.models)
    warm_up(codec, ctx.x0())
    obs, grants = ctx.inbox(f"plant/obs/{s}"), ctx.inbox("rate/grant")
    fault = spec.faults.get(str(s), "")
    junk = stream(spec.seed, f"fault/{s}")
    var = {False: scn.noise.good, True: scn.noise.bad}

    async def run() -> None:
        state, _ = codec.init_state(ctx.x0())
        for t in range(spec.slots):
            deadline = ctx.tick(t) + spec.deadline * spec.period if ctx.realtime else None
            got, grant = await obs.get(t, deadline), await grants.get(t, deadline)
            if got is None or grant is None:
                continue
            _, _, bad, y = wire.decode_obs(got[0])
            r = int(wire.decode_grant(grant[0], scn.S)[1][s])
            rt = torch.tensor([r])
            w = torch.full((1, codec.n_y), var[bad], dtype=torch.float64)
            q, state = codec.encode(as_batch(y), w, rt, state)
            payload = codec.pack(q.detach().numpy(), np.array([r]))[0]
            bits = int(codec.bits(rt)[0])
            msg = wire.encode_codeword(wire.Codeword(t, s, bits, payload))
            if fault == "garbage":
                msg = junk.bytes(int(junk.integers(0, 24)))
            elif fault == "over-budget":
                msg = wire.encode_codeword(wire.Codeword(t, s, bits + 8, payload + b"\x00"))  # well-formed, 8 bits over
            elif fault.startswith("slow:"):
                await asyncio.sleep(float(fault[5:]))
            ctx.node.put(f"sensor/{s}/tx", msg)

    return run


if __name__ == "__main__":
    serve("sensor", setup, per_sensor=True)
