"""The floor for a realtime stall: the same loop with every sensor silent for the stall's slots, in-process.

A fusion, link or sensor stopped for 4 s leaves the controller without measurements for those slots at
best: `python bench/blackout.py` runs the simulator (paper-multi, dpcm, 2 bits per element, 200 slots) with
every rate 0 in slots 40..79 (the filter predicts, the controller acts on the prediction, the codecs step
at r = 0: a stall that costs no time to recover from) against the same episodes without, and prints the
mean stage cost per 10-slot block after the blackout with its paired excess and standard error over
`--episodes` episodes. Whatever excess is left in a block is the plant's own, not the emulator's.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.core.policy import Fixed, RatePolicy  # noqa: E402
from scc_net.core.rng import draw_tapes  # noqa: E402
from scc_net.core.scenario import load  # noqa: E402
from scc_net.codecs.schemes import codecs_for  # noqa: E402
from scc_net.core.sim import System, rollout  # noqa: E402


class Blackout(RatePolicy):
    """`inner`, except r = 0 for every sensor in slots [start, stop)."""

    def __init__(self, inner: RatePolicy, start: int, stop: int):
        self.inner, self.start, self.stop = inner, start, stop

    def act(self, obs, state):
        r, state = self.inner.act(obs, state)
        return (torch.zeros_like(r) if self.start <= obs.t < self.stop else r), state


def costs(scn, policy, episodes: int, seed: int, slots: int) -> np.ndarray:
    sys_ = System(scn, codecs_for("dpcm", scn), budget=0.0)
    ro = rollout(sys_, policy, draw_tapes(scn, seed, episodes, slots), slots, hash_codewords=False, record=True)
    return ro.traj["cost"]  # (E, T)


def sem(d: np.ndarray) -> str:
    return f" ± {d.std(ddof=1) / np.sqrt(len(d)):.1f}" if len(d) > 1 else ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=40)
    ap.add_argument("--stop", type=int, default=80)
    ap.add_argument("--rate", type=int, default=2)
    args = ap.parse_args()
    scn, slots = load("paper-multi"), 200
    base = costs(scn, Fixed(args.rate, scn.S), args.episodes, args.seed, slots)
    dark = costs(scn, Blackout(Fixed(args.rate, scn.S), args.start, args.stop), args.episodes, args.seed, slots)
    print(f"paper-multi, dpcm at {args.rate} bits per element, every sensor silent in slots {args.start}..{args.stop - 1}, "
          f"{args.episodes} episodes (seed {args.seed}): mean stage cost per block, paired excess ± SEM")
    for a in range(args.stop, slots - 9, 10):
        b, d = base[:, a:a + 10].mean(1), dark[:, a:a + 10].mean(1)
        diff = d - b
        print(f"  slots {a:3d}..{a + 9:3d}: {b.mean():8.1f} -> {d.mean():8.1f}   excess {diff.mean():8.1f}{sem(diff)}")
    for lo in (120, 130):
        diff = dark[:, lo:].mean(1) - base[:, lo:].mean(1)
        print(f"slots {lo}..{slots - 1}: excess {diff.mean():.2f}{sem(diff)} (fault-free mean {base[:, lo:].mean():.1f})")


if __name__ == "__main__":
    main()
