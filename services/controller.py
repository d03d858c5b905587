"""Controller: u_t = -K (x̂_t,ctl - x_des,t,ctl) on the fusion's estimate. Never sees the true state.

The desired trajectory is known (it starts at the known x_0 and evolves as
x_des,t+1 = A x_des,t), so the controller rolls it forward itself. In realtime,
a slot whose estimate has not come by 0.9 of the slot is controlled on the model's
prediction from the last estimate it had, x̂_t = F x̂_t-1 + G u_t-1 + H x_des,t-1 (the
filter's own time update, with the control it sent), so that a fusion that stalls
does not leave the vehicle coasting; `controller/inputs` says so for `replay --verify`.
Before the first estimate there is nothing to predict from, and no control (the plant
coasts). Its health report counts the slots without an estimate in time (`missed`) and
those it controlled on a prediction (`predicted`).
"""
from __future__ import annotations

from scc_net.emulator import wire
from scc_net.emulator.messages import Control, Estimate
from scc_net.core.kalman import kf_predict_mean
from scc_net.core.plant import mv
from scc_net.emulator.service import Context, as_batch, serve
from scc_net.core.sim import System, control_law


PREDICT_MARGIN = 0.1  # of a slot: an estimate not in by then is predicted, so the control still reaches the plant


def setup(ctx: Context):
    spec, scn = ctx.spec, ctx.scn
    sys_ = System(scn, codecs=[], budget=0.0, control=spec.scheme != "no-control")
    estimates = ctx.inbox("fusion/estimate")

    async def run() -> dict:
        x_des = x_des_prev = ctx.x_des0()
        x_hat = u = None  # what it controlled the last slot on, and with
        missed = predicted = 0
        for t in range(spec.slots):
            got = await estimates.get(t, deadline=ctx.tick(t + 1 - PREDICT_MARGIN) if ctx.realtime else None)
            missed += got is None
            if got is not None:
                x_hat = as_batch(Estimate.decode(got[0], ctx.sizes).x_hat)
            elif x_hat is not None:
                x_hat = kf_predict_mean(x_hat, u, x_des_prev, sys_.m)
                predicted += 1
                ctx.node.put("controller/inputs", wire.encode_json(t, {"predicted": True}))
            if x_hat is not None:
                u = control_law(sys_, x_hat, x_des)
                ctx.node.put("controller/u", Control(t, u[0].numpy()).encode())
            x_des_prev, x_des = x_des, mv(sys_.m["A"], x_des)
        return {"missed": missed, "predicted": predicted}

    return run


if __name__ == "__main__":
    serve("controller", setup)
