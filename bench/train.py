"""Codec training and inference speed: `python bench/train.py [--steps N]`.

Prints training steps per second for each level (L1, L2, L3) and size (small, paper) with
the shipped settings (batch 64, L3 batch 32, 100-slot backpropagation window after a
200-slot burn-in, one thread), and the codec inference time per slot at B = 1 (encoder +
decoder, no gradient), which bounds a learned-codec emulator's slot rate.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.learned import LearnedCodec  # noqa: E402
from scc_net.scenario import load  # noqa: E402
from scc_net.shipped import L3_BATCH  # noqa: E402
from scc_net.train import collect, level_loss, random_rates, training_scenario, y_scale  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3, help="timed steps per row (after one warm-up)")
    ap.add_argument("--sizes", default="small,paper")
    a = ap.parse_args()
    torch.set_num_threads(1)
    scn = training_scenario(load("paper-single"), 0)
    data = collect(scn, 1, 64, scn.slots)
    print("| size | level | batch | steps/s | s/step |\n|---|---|---|---|---|")
    for size in a.sizes.split(","):
        torch.manual_seed(0)
        codec = LearnedCodec(20, 3, size=size, recurrent=True, y_scale=y_scale(data))
        opt = torch.optim.Adam(codec.parameters(), lr=1e-4)
        gen = torch.Generator().manual_seed(0)
        for level in ("L1", "L2", "L3"):
            B = L3_BATCH if level == "L3" else 64
            times = []
            for i in range(a.steps + 1):
                t0 = time.perf_counter()
                loss = level_loss(level, codec, scn, data, random_rates(B, gen), 1, i * B, 200, 100)
                opt.zero_grad()
                loss.backward()
                opt.step()
                times.append(time.perf_counter() - t0)
            s = sum(times[1:]) / a.steps
            print(f"| {size} | {level} | {B} | {1 / s:.2f} | {s:.2f} |", flush=True)
    print("\n| size | arch | params | inference ms/slot (B = 1, enc + dec) | slots/s bound |\n|---|---|---|---|---|")
    y, w, r = data.y[:1, 0], data.w[:1, 0], torch.tensor([2])
    for size in a.sizes.split(","):
        for rec in (True, False):
            codec = LearnedCodec(20, 3, size=size, recurrent=rec)
            with torch.no_grad():
                enc, dec = codec.init_state(data.x[:1, 0])
                n, t0 = 0, time.perf_counter()
                while time.perf_counter() - t0 < 1.0:
                    q, enc = codec.encode(y, w, r, enc)
                    _, dec = codec.decode(q, w, r, dec)
                    n += 1
                ms = (time.perf_counter() - t0) / n * 1e3
            params = sum(p.numel() for p in codec.parameters())
            print(f"| {size} | {'gru' if rec else 'ae'} | {params} | {ms:.3f} | {1e3 / ms:.0f} |", flush=True)


if __name__ == "__main__":
    main()
