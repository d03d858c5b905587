"""Controller: u_t = -K (x̂_t,ctl - x_des,t,ctl) on the fusion's estimate. Never sees the true state.

The desired trajectory is known (it starts at the known x_0 and evolves as
x_des,t+1 = A x_des,t), so the controller rolls it forward itself. In realtime,
a slot whose estimate has not come by the slot's end gets no control (the plant
coasts).
"""
from __future__ import annotations

from scc_net import wire
from scc_net.plant import mv
from scc_net.service import Context, as_batch, serve
from scc_net.sim import System, control_law


def setup(ctx: Context):
    spec, scn = ctx.spec, ctx.scn
    sys_ = System(scn, codecs=[], budget=0.0, control=spec.scheme != "no-control")
    estimates = ctx.inbox("fusion/estimate")

    async def run() -> None:
        x_des = ctx.x0()
        for t in range(spec.slots):
            got = await estimates.get(t, deadline=ctx.tick(t + 1) if ctx.realtime else None)
            if got is not None:
                u = control_law(sys_, as_batch(wire.decode_floats(got[0], wire.T.ESTIMATE)[1][:8]), x_des)
                ctx.node.put("controller/u", wire.encode_floats(wire.T.CONTROL, t, u[0].numpy()))
            x_des = mv(sys_.m["A"], x_des)

    return run


if __name__ == "__main__":
    serve("controller", setup)
