"""How a deployed agent realises its policy: `python bench/deploy_rule.py [--episodes 64] [--seed 0]`.

`PPOPolicy` grants each sensor its policy's mean rate E_π[r], error-diffused. This runs shipped
agents' weights, ungated (the gate, `gate_agent.gate_budgets`, decides where a deployed agent runs at
all; this measures what its weights do), at the budgets where they departed most from their
classical teacher, once so and once realising the policy's mode wherever it holds at least half
the probability (`sharp_mode`), and prints each one's paired difference to its teacher on its
level's metric (paper-multi, the same episodes as `reproduce rate`). One thread.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.rate.assemble import build  # noqa: E402
from scc_net.core.levels import episode_loss  # noqa: E402
from scc_net.core.scenario import load  # noqa: E402
from scc_net.core.sim import evaluate  # noqa: E402

# (agent, its codecs, its teacher, budget, level)
CASES = [("ppo-l1-dpcm", "dpcm", "equal", 16.0, "L1"),
         ("ppo-l1-dpcm-alloc-l1", "dpcm-alloc-l1", "equal", 16.0, "L1"),
         ("ppo-l1-dpcm-alloc-l1", "dpcm-alloc-l1", "equal", 2.0, "L1"),
         ("ppo-l2-dpcm-alloc-l2", "dpcm-alloc-l2", "greedy-l2", 12.0, "L2"),
         ("ppo-l3", "kgru-l3", "greedy-l3", 2.0, "L3")]
METRIC = {"L1": "rec_mse", "L2": "est_mse", "L3": "lqr_cost"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    scn = load("paper-multi")
    print("| agent | R | metric | agent − teacher (mean rate: the deployment rule, ungated) | agent − teacher (mode where sharp) |\n"
          "|---|---|---|---|---|")
    for agent, scheme, teacher, R, level in CASES:
        ref = episode_loss(level, evaluate(*build(scn, scheme, teacher, budget=R), a.episodes, a.seed))
        cells = []
        for sharp in (False, True):
            sys_, pol = build(scn, scheme, agent, budget=R)
            pol.on, pol.sharp_mode = None, sharp  # the weights everywhere: no gate
            d = episode_loss(level, evaluate(sys_, pol, a.episodes, a.seed)) - ref
            cells.append(f"{float(d.mean()):+.4g} ± {float(d.std()) / math.sqrt(len(d)):.2g}")
        print(f"| {agent} (teacher {teacher}) | {R:g} | {METRIC[level]} | {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main()
