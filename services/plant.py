"""Plant service: true state, desired trajectories and noise states; raw observations out, control in.

Owns the run's plant and sensor noise streams (`scc_net.core.rng`), so it draws the
same numbers as the in-process simulator. Publishes per slot: `plant/noise`
(noise state of every sensor), `plant/obs/<s>` (y_t^s for sensor s only) and,
for the launcher and recorder, `plant/truth` (x_t, x_des,t, u_t, J_t). Once it has acted it publishes
`plant/applied`: the control it applied, u = 0 when the control missed the slot (realtime) and the
vehicle coasted; the fusion predicts with that, as a real one hears back from its actuator.
"""
from __future__ import annotations

import asyncio
import time

import torch

from scc_net.emulator import wire
from scc_net.emulator.messages import Control, Noise, Observation, Truth
from scc_net.core.plant import plant_step, stage_cost
from scc_net.core.rng import draw_tapes
from scc_net.emulator.service import Context, as_batch, serve
from scc_net.core.sim import System, observe, slot_noise


def setup(ctx: Context):
    spec, scn, node = ctx.spec, ctx.scn, ctx.node
    sys_ = System(scn, codecs=[], budget=0.0)
    tapes = draw_tapes(scn, spec.seed, 1, spec.slots)
    controls = ctx.inbox("controller/u")
    kept = ctx.keep("plant/noise", "plant/applied")  # the fusion's filter cannot miss either

    async def run() -> None:
        x = ctx.x0()
        x_des = sys_.plant.x_des0(x)
        misses = 0
        lateness = []  # realtime: slot start minus its scheduled tick, seconds
        t_start = time.time()
        for t in range(spec.slots):
            if ctx.realtime:
                await asyncio.sleep(max(0.0, ctx.tick(t) - time.time()))
                lateness.append(time.time() - ctx.tick(t))
            noise = slot_noise(tapes, t)
            ys, _ = observe(sys_, x, noise)
            bad = noise.bad[0].numpy()
            kept.put("plant/noise", Noise(t, bad).encode())
            for s, y in enumerate(ys):
                node.put(f"plant/obs/{s}", Observation(t, s, bool(bad[s]), y[0].numpy()).encode())
            got = await controls.get(t, deadline=ctx.tick(t + 1) if ctx.realtime else None)
            if got is None:  # realtime: the control missed the slot; the vehicle coasts
                u = torch.zeros(1, ctx.sizes.n_u, dtype=torch.float64)
                misses += 1
            else:
                u = as_batch(Control.decode(got[0], ctx.sizes).u)
            kept.put("plant/applied", Control(t, u[0].numpy()).encode())  # the actuator's word
            cost = stage_cost(x, x_des, u, sys_.m)
            node.put("plant/truth", Truth(t, x[0].numpy(), x_des[0].numpy(), u[0].numpy(), float(cost[0]),
                                          got is None).encode())
            x, x_des = plant_step(x, x_des, u, noise.v, sys_.m)
        loop_s = time.time() - t_start
        node.put("plant/stats", wire.encode_json(spec.slots, {"control_misses": misses, "loop_s": loop_s,
                                                                "lateness_s": lateness}))
        ctx.log.info("ran %d slots, %d control misses", spec.slots, misses)

    return run


if __name__ == "__main__":
    serve("plant", setup)
