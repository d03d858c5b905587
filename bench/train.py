"""Codec training and inference speed: `python bench/train.py [--steps N]`.

Prints, for each codec family and level, episode-slots per second of gradient (batch × window ÷ step
time, the burn-in excluded from the numerator) with the shipped settings: the paper's GRU-AE
(`gru`, batch 64 at L1/L2 offline, 32 at L3 (and 256, to show what batching alone buys), 100-slot
window after a 200-slot burn-in) and the
Kalman-aided kGRU-AE (`kgru`, closed loop at every level, batch 128 and 256, and 512 and 1024 at L3 to show
where batching stops paying, and 1024 with groups of 8 episodes sharing their channel (`--share 8`),
100-slot window after a 50-slot burn-in), one thread; and the codec inference time per slot at B = 1 (encoder + decoder, no
gradient), which bounds a learned-codec emulator's slot rate.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.codecs import models  # noqa: E402
from scc_net.codecs.learned import LearnedCodec  # noqa: E402
from scc_net.core.scenario import load  # noqa: E402
from scc_net.study.shipped import KA_BATCH, L3_BATCH  # noqa: E402
from scc_net.study.losses import collect, group_rates, level_loss, training_scenario, y_scale  # noqa: E402

WINDOW = 100


def _time(codec, level, scn, data, B, burn_in, steps, gen, share=1) -> float:
    opt = torch.optim.Adam(codec.parameters(), lr=1e-4)
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        loss = level_loss(level, codec, scn, data, group_rates(B, share, gen), 1, i * B, burn_in, WINDOW, share)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return sum(times[1:]) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3, help="timed steps per row (after one warm-up)")
    ap.add_argument("--sizes", default="small,paper", help="GRU-AE sizes (default: %(default)s)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    scn = training_scenario(load("paper-single"), 0)
    data = collect(scn, 1, 64, scn.slots)
    print("| codec | size | level | batch | s/step | episode-slots/s of gradient |\n|---|---|---|---|---|---|")
    for size in a.sizes.split(","):
        torch.manual_seed(0)
        codec = LearnedCodec(20, 3, size=size, recurrent=True, y_scale=y_scale(data))
        gen = torch.Generator().manual_seed(0)
        for level, B in (("L1", 64), ("L2", 64), ("L3", L3_BATCH), ("L3", 8 * L3_BATCH)):
            if size == "paper" and B > 64:
                continue  # minutes per step
            s = _time(codec, level, scn, data if level != "L3" else None, B, 200, a.steps, gen)
            print(f"| gru | {size} | {level} | {B} | {s:.2f} | {B * WINDOW / s:.0f} |", flush=True)
    gen = torch.Generator().manual_seed(0)
    for level in ("L1", "L2", "L3"):
        torch.manual_seed(0)
        meta = models.meta_for(load("paper-single"), 0, "kgru", "small", level, 1.0)
        codec = models.build_codec(meta, scn, 0).train()
        for B, share in ((KA_BATCH, 1), (2 * KA_BATCH, 1), *(((4 * KA_BATCH, 1), (8 * KA_BATCH, 1), (8 * KA_BATCH, 8))
                                                           if level == "L3" else ())):
            s = _time(codec, level, scn, None, B, 50, a.steps, gen, share)
            shared = f", --share {share}" if share > 1 else ""
            print(f"| kgru ({meta['base']}){shared} | small | {level} | {B} | {s:.2f} | {B * WINDOW / s:.0f} |", flush=True)
    print("\n| codec | params | inference ms/slot (B = 1, enc + dec) | slots/s bound |\n|---|---|---|---|")
    y, w, r = data.y[:1, 0], data.w[:1, 0], torch.tensor([2])
    full = load("paper-single")
    candidates = [(f"gru {size}", LearnedCodec(20, 3, size=size, recurrent=True)) for size in a.sizes.split(",")]
    candidates += [(f"ae {size}", LearnedCodec(20, 3, size=size, recurrent=False)) for size in a.sizes.split(",")]
    candidates += [(f"{arch} ({models.skip_scheme(full, 'L3')})",
                    models.build_codec(models.meta_for(full, 0, arch, "small", "L3", 1.0), full, 0))
                   for arch in ("kgru", "kae")]
    for name, codec in candidates:
        with torch.no_grad():
            enc, dec = codec.init_state(data.x[:1, 0])
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < 1.0:
                q, enc = codec.encode(y, w, r, enc)
                codec.replica = None  # the emulator's fusion decodes from the bytes, without the sensor's replica
                _, dec = codec.decode(q, w, r, dec)
                n += 1
            ms = (time.perf_counter() - t0) / n * 1e3
        params = sum(p.numel() for p in codec.parameters())
        print(f"| {name} | {params} | {ms:.3f} | {1e3 / ms:.0f} |", flush=True)


if __name__ == "__main__":
    main()
