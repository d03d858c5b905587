"""Sensor service (one per sensor, one or several to a process): encodes y_t^s under the granted bits, publishes it.

Fault injection for tests and what-if runs (`faults` in the run spec):
`garbage` sends random bytes, `over-budget` declares and sends 8 bits more than
granted, `slow:SECONDS` sleeps before every send, `late:P` (realtime) holds each codeword past its
deadline with probability P (seeded).

The link acknowledges every slot (`link/ack/<s>`: the rate the decoder will decode that slot's
codeword at, 0 when nothing usable got through). A predictive encoder holds a replica of its
decoder, so before it codes slot t it waits for slot t-1's acknowledgement and, if the codeword
was lost, late, dropped or cut, re-runs that slot at the acknowledged rate: encoder and decoder
stay in step whatever the link did. An acknowledgement it never got (its session lapsed while it was
stopped) it asks the link for again; until it has it, it sends nothing.

In realtime a slot whose observation, grant or previous acknowledgement has not come by the
codeword's deadline is skipped (nothing sent, the shim counts a deadline miss, the decoder runs
at r = 0, and so does the encoder, once the acknowledgement it waits on has come), so a sensor
that was stopped or cut off resumes with the current slot instead of waiting forever for
messages that were never delivered to it. A slot whose observation never came is coded at r = 0
with the last observation received: exact for dpcm, whose r = 0 step reads neither y nor W.

With the scenario's downlink the sensor instead runs a replica of the fusion centre from
`fusion/downlink` (one slot behind it) and codes against its prior, which is the fusion's own.
"""
from __future__ import annotations

import asyncio
import time
from typing import Any, NamedTuple

import numpy as np
import torch

from scc_net.emulator import wire
from scc_net.emulator.messages import Grant, Observation
from scc_net.emulator.fusion import FusionCentre
from scc_net.core.rng import stream
from scc_net.codecs.schemes import codec_for
from scc_net.emulator.service import LOCKSTEP_TIMEOUT, RESEND_AFTER, Context, as_batch, serve, warm_up


class Sent(NamedTuple):
    """A slot's codeword as sent, with the encoder states before and after it."""

    slot: int
    y: torch.Tensor
    w: torch.Tensor
    r: int
    before: Any
    after: Any


def setup(ctx: Context):
    spec, scn, s = ctx.spec, ctx.scn, ctx.sensor
    codec = codec_for(spec.scheme, scn, s, spec.models)
    warm_up(codec, ctx.x0())
    obs, grants, acks = ctx.inbox(f"plant/obs/{s}"), ctx.inbox("rate/grant"), ctx.inbox(f"link/ack/{s}")
    fault = spec.faults.get(str(s), "")
    junk = stream(spec.seed, f"fault/{s}")
    var = {False: scn.noise.good, True: scn.noise.bad}
    silent = torch.tensor([0])

    def settle(sent: Sent, rate: int, since: list) -> Any:
        """The encoder state after the acknowledged slot and the silent slots `since` it."""
        state = sent.after if rate == sent.r else codec.encode(sent.y, sent.w, torch.tensor([rate]), sent.before)[1]
        for y, w in since:
            state = codec.encode(y, w, silent, state)[1]
        return state

    fusion = FusionCentre(scn, spec.scheme, ctx.x0(), spec.models) if scn.downlink else None
    downlinks = ctx.inbox("fusion/downlink") if fusion is not None else None

    async def catch_up(t: int, deadline: float | None) -> bool:
        """Bring the fusion replica to slot t's prior from the downlink; False if a message is not in yet."""
        while fusion.t < t - 1:
            got = await downlinks.get(fusion.t + 1, deadline, late_ok=True)
            if got is None:
                return False
            fusion.replay(got[0])
        return True

    async def acknowledgement(slot: int, deadline: float | None):
        """Slot `slot`'s acknowledgement: lockstep waits for it; realtime until this slot's deadline, and asks
        the link again for one long overdue (lost while this sensor's session lapsed), which still settles."""
        if deadline is None:
            return await acks.need(slot, LOCKSTEP_TIMEOUT)
        got = await acks.get(slot, deadline, late_ok=True)
        if got is None and time.time() > ctx.tick(slot + 1) + RESEND_AFTER:
            acks.ask(slot)
        return got

    async def run() -> None:
        state, _ = codec.init_state(ctx.x0())
        y = torch.zeros(1, codec.n_y, dtype=torch.float64)  # only until the first observation comes
        w = torch.full((1, codec.n_y), var[False], dtype=torch.float64)
        sent: Sent | None = None  # the last codeword sent, until the link acknowledges it
        since: list = []  # (y, W) of the slots after it that sent nothing
        for t in range(spec.slots):
            deadline = ctx.tick(t) + spec.deadline * spec.period if ctx.realtime else None
            # Last slot's downlink or acknowledgement first: it comes before this slot's observation, and
            # working on it while that is on its way keeps it off the slot's critical path.
            if fusion is not None:  # the downlink: code against the fusion's own prior, no acknowledgement needed
                caught_up = await catch_up(t, deadline)
            elif sent is not None and (ack := await acknowledgement(sent.slot, deadline)) is not None:
                state, sent, since = settle(sent, wire.decode_ack(ack[0])[2], since), None, []
            got, grant = await obs.get(t, deadline), await grants.get(t, deadline)
            if got is not None:
                obs_t = Observation.decode(got[0], ctx.sizes)
                bad, y_t = obs_t.bad, obs_t.y
                y, w = as_batch(y_t), torch.full((1, codec.n_y), var[bad], dtype=torch.float64)
            if fusion is not None:
                if not caught_up or got is None or grant is None:
                    continue
                if codec.downlink == "prior":
                    state = codec.prior_state(fusion.x_prior, fusion.P_prior, fusion.x_des)[0]
            if sent is not None or got is None or grant is None:  # nothing goes out: the decoder runs at r = 0
                if sent is None:
                    state = codec.encode(y, w, silent, state)[1]
                else:
                    since.append((y, w))
                continue
            r = int(Grant.decode(grant[0], ctx.sizes).r[s])
            rt = torch.tensor([r])
            q, after = codec.encode(y, w, rt, state)
            if fusion is None:
                sent, state = Sent(t, y, w, r, state, after), after
            payload = codec.pack(q.detach().numpy(), np.array([r]))[0]
            bits = int(codec.bits(rt)[0])
            msg = wire.encode_codeword(wire.Codeword(t, s, bits, payload))
            if fault == "garbage":
                msg = junk.bytes(int(junk.integers(0, 24)))
            elif fault == "over-budget":
                msg = wire.encode_codeword(wire.Codeword(t, s, bits + 8, payload + b"\x00"))  # well-formed, 8 bits over
            elif fault.startswith("slow:"):
                await asyncio.sleep(float(fault[5:]))
            elif fault.startswith("late:") and deadline is not None and junk.random() < float(fault[5:]):
                await asyncio.sleep(max(0.0, deadline - time.time()) + 0.1 * spec.period)  # past its deadline
            ctx.node.put(f"sensor/{s}/tx", msg)

    return run


if __name__ == "__main__":
    serve("sensor", setup, per_sensor=True)
