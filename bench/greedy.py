"""Is the greedy allocator myopic? `python bench/greedy.py [--episodes 32] [--budgets 2,4,16]`.

Runs greedy-l2 and greedy-l3 on paper-multi (dpcm codecs) with and without a one-slot
look-ahead (`Greedy(lookahead=True)`: each grant is scored by the mean of this slot's loss
and the next slot's, were the same grants made again) on the same episodes, and prints
both costs and their paired difference. One thread.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.rate.policies import BETA, Greedy  # noqa: E402
from scc_net.core.scenario import load  # noqa: E402
from scc_net.codecs.schemes import codecs_for  # noqa: E402
from scc_net.core.sim import System, evaluate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--budgets", default="2,4,16")
    ap.add_argument("--seed", type=int, default=11)
    a = ap.parse_args()
    torch.set_num_threads(1)
    scn = load("paper-multi")
    codecs = codecs_for("dpcm", scn)
    print("| level | R | metric | myopic | look-ahead | look-ahead − myopic (paired) |\n|---|---|---|---|---|---|")
    for level, metric in (("L3", "cost"), ("L2", "est")):
        for R in (float(b) for b in a.budgets.split(",")):
            ro = {la: evaluate(System(scn, codecs, budget=R), Greedy(level, scn, R, BETA[level], scn.slots, la),
                               a.episodes, a.seed) for la in (False, True)}
            m = {la: getattr(r, metric) for la, r in ro.items()}
            d = (m[True] - m[False]).numpy()
            print(f"| {level} | {R:g} | {'LQR cost' if metric == 'cost' else 'est_mse'} | {float(m[False].mean()):.3f} | "
                  f"{float(m[True].mean()):.3f} | {d.mean():+.3f} ± {d.std(ddof=1) / len(d) ** 0.5:.3f} |", flush=True)


if __name__ == "__main__":
    main()
