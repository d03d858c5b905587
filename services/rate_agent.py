"""Rate agent: grants r_t^s to every sensor each slot from the policy and the virtual queue.

It sees what the paper's U_l,t holds: the noise states W_t, its own virtual queue
V_t and (from fusion) x̂_t-1, Σ_t-1|t-1, plus the known desired state. In realtime,
a slot whose noise state has not come by the slot's end gets no grant (every
receiver takes r = 0: no bits are spent).
"""
from __future__ import annotations

import torch

from scc_net.emulator.messages import Estimate, Grant, Noise, Queue
from scc_net.core.plant import mv
from scc_net.core.policy import PolicyObs
from scc_net.rate.assemble import build
from scc_net.emulator.service import Context, as_batch, serve
from scc_net.core.sim import queue_step


def setup(ctx: Context):
    spec, scn = ctx.spec, ctx.scn
    sys_, policy = build(scn, spec.scheme, spec.policy, spec.rate, spec.budget, spec.models, spec.slots)
    noise_in, estimates = ctx.inbox("plant/noise"), ctx.inbox("fusion/estimate")

    async def run() -> None:
        pst = policy.init_state(1)
        x0 = ctx.x0()
        n_x = ctx.sizes.n_x
        x_post, P_post, x_des = x0, scn.sigma0 * torch.eye(n_x, dtype=torch.float64).unsqueeze(0), ctx.x_des0()
        V = torch.zeros(1, dtype=torch.float64)
        for t in range(spec.slots):
            if t > 0:
                got = await estimates.get(t - 1, deadline=ctx.tick(t) if ctx.realtime else None)
                if got is not None:
                    est = Estimate.decode(got[0], ctx.sizes)
                    x_post, P_post = as_batch(est.x_hat), torch.as_tensor(est.Sigma).unsqueeze(0)
            got = await noise_in.get(t, deadline=ctx.tick(t + 1) if ctx.realtime else None)
            bits = torch.zeros(1, scn.S)  # no grant: the sensors send nothing
            if got is not None:
                bad = torch.as_tensor(Noise.decode(got[0], ctx.sizes).bad).unsqueeze(0)
                r, pst = policy.act(PolicyObs(t, bad, V, x_post, P_post, x_des), pst)
                ctx.node.put("rate/grant", Grant(t, r[0].numpy()).encode())
                bits = torch.stack([c.bits(r[:, s]) for s, c in enumerate(sys_.codecs)], -1)
            ctx.node.put("rate/queue", Queue(t, float(V[0])).encode())
            V = queue_step(V, bits, sys_.budget)
            x_des = mv(sys_.m["A"], x_des)

    return run


if __name__ == "__main__":
    serve("rate_agent", setup)
