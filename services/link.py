"""Link shim: every codeword crosses it; it admits only what fits the slot's grant.

For each sensor and slot it applies `scc_net.emulator.shim.admit` (the bytes parse, name the right slot and
sensor, and declare no more bits than granted). Over-
budget or malformed messages are dropped and counted (over-budget ones are
truncated instead where the spec says so and the codec is prefix-decodable);
they never reach fusion. Seeded Bernoulli / Gilbert-Elliott loss from the
scenario applies to admitted codewords (their bits still count as spent), and a
link with a delay of d slots delivers slot t's codeword in slot t + d. In realtime mode a codeword must arrive
within `deadline` x period of its slot's start, else it counts as nothing sent; it is judged against its
own slot's grant, which may come after it (the shim waits for the grant up to the end of the next slot).
Exactly one `link/rx/<s>` message per sensor and slot goes to fusion, so fusion
never waits on a dead sensor. With it goes one `link/ack/<s>` to the sensor: the rate its decoder
will decode that slot's codeword at (0 when nothing usable gets through), so that a stateful
encoder whose codeword was lost, late, dropped or truncated moves on exactly as its decoder does.
Its bytes count with the header bytes. Both are kept (`service.History`) and sent again to a reader that
missed one (a fusion or sensor whose session lapsed while it was stopped).
"""
from __future__ import annotations

import torch

from scc_net.emulator import wire
from scc_net.emulator.messages import Grant
from scc_net.emulator.fusion import received
from scc_net.core.rng import link_losses
from scc_net.codecs.schemes import codecs_for
from scc_net.emulator.service import Context, serve
from scc_net.emulator.shim import COUNTED, COUNTERS, ON_LINK, admit, lose


def setup(ctx: Context):
    spec, scn, node = ctx.spec, ctx.scn, ctx.node
    codecs = codecs_for(spec.scheme, scn, spec.models)
    truncate = spec.over_budget == "truncate"
    lost = link_losses(scn, spec.seed, 0, spec.slots)
    grants = ctx.inbox("rate/grant")
    tx = [ctx.inbox(f"sensor/{s}/tx") for s in range(scn.S)]
    stats = [dict.fromkeys(COUNTERS, 0) for _ in range(scn.S)]
    delays = [sen.link.delay for sen in scn.sensors]
    kept = ctx.keep("link/rx/", "link/ack/")  # fusion's decoders and the sensors' replicas cannot miss one

    async def run() -> None:
        pipes: list[list[tuple[wire.Codeword, wire.RxStatus]]] = [[] for _ in range(scn.S)]
        for t in range(spec.slots):
            deadline = ctx.tick(t) + spec.deadline * spec.period if ctx.realtime else None
            got = await grants.get(t, deadline=ctx.grant_deadline(t))
            r = Grant.decode(got[0], ctx.sizes).r if got else [0] * scn.S
            if got is None:  # realtime: none in time, so nothing is admitted; said for `replay --verify`
                node.put("link/inputs", wire.encode_json(t, {"grant": False}))
            for s, codec in enumerate(codecs):
                st = stats[s]
                granted = int(codec.bits(torch.tensor([int(r[s])]))[0])
                msg = await tx[s].get(t, deadline=deadline)
                if msg is None:
                    cw, status = wire.Codeword(t, s, 0, b""), wire.RxStatus.DEADLINE
                else:
                    data = msg[0]
                    st["header_bytes"] += min(len(data), wire.CODEWORD_HEADER_BYTES)
                    cw, status, offered = admit(data, s, t, granted, truncate and codec.prefix_decodable)
                    st["offered_bits"] += offered
                    if status in ON_LINK:
                        st["admitted_bits"] += cw.bits
                    cw, status = lose(cw, status, lost[t, s])
                if key := COUNTED.get(status):
                    st[key] += 1
                pipes[s].append((cw, status))
                kept.put(f"link/ack/{s}", wire.encode_ack(t, s, received(codec, cw, status, int(r[s]))[0] or 0))
                st["header_bytes"] += wire.ACK_BYTES
                # Deliver what is due now (slot t - d_s), or a placeholder while the pipe fills.
                if pipes[s][0][0].slot + delays[s] == t:
                    kept.put(f"link/rx/{s}", wire.encode_rx(*pipes[s].pop(0), delivered=t))
                else:
                    none = wire.Codeword(wire.NO_SLOT, s, 0, b"")
                    kept.put(f"link/rx/{s}", wire.encode_rx(none, wire.RxStatus.EMPTY, delivered=t))
        for s, pipe in enumerate(pipes):  # the run ends before these arrive
            for cw, status in pipe:
                out = wire.RxStatus.IN_FLIGHT if status in (*ON_LINK, wire.RxStatus.LOST) else status
                kept.put(f"link/rx/{s}", wire.encode_rx(cw, out, delivered=spec.slots))
        node.put("link/stats", wire.encode_json(spec.slots, {"sensors": stats}))
        ctx.log.info("shim counters: %s", stats)

    return run


if __name__ == "__main__":
    serve("link", setup)
