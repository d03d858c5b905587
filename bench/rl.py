"""Rate-allocation environment and PPO speed: `python bench/rl.py [--steps N] [--envs 1,64,1024]`.

Prints environment slots per second of `RateVectorEnv` (all environments in one batched
`sim.step`) against gymnasium's `SyncVectorEnv` over the same number of single `RateEnv`s
(a Python loop of B = 1 simulators), on paper-multi with dpcm codecs and with the L3 GRU-AEs,
random actions, one thread. Then PPO's wall time per level: seconds per training episode
(32 environments x 500 slots, the shipped settings) and the shipped agents' recorded wall
times from their cards (cloning included).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from gymnasium.vector import SyncVectorEnv

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.rate import ppo  # noqa: E402
from scc_net.rate.registry import agent_name  # noqa: E402
from scc_net.rate.envs import RateEnv, RateVectorEnv  # noqa: E402
from scc_net.codecs.models import DEFAULT_MODELS  # noqa: E402


def slots_per_s(env, steps: int) -> float:
    env.reset(seed=0)
    env.step(env.action_space.sample())  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(env.action_space.sample())
    return env.num_envs * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per row (after one warm-up)")
    ap.add_argument("--envs", default="1,64,1024", help="environment counts")
    ap.add_argument("--codecs", default="dpcm,level", help="codec families: dpcm and/or level (gru-l3)")
    ap.add_argument("--ppo-episodes", type=int, default=1, help="timed PPO training episodes per level (0: skip)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    print("| codecs | envs | RateVectorEnv slots/s | SyncVectorEnv slots/s | speed-up |\n|---|---|---|---|---|")
    for codecs in a.codecs.split(","):
        for n in (int(x) for x in a.envs.split(",")):
            vec = slots_per_s(RateVectorEnv(num_envs=n, codecs=codecs, horizon=a.steps + 2), a.steps)
            # The loop of single environments is n times slower per step; time fewer steps of it.
            sync_steps = max(2, a.steps * 8 // max(n, 8))
            sync = SyncVectorEnv([lambda c=codecs, k=sync_steps: RateEnv(codecs=c, horizon=k + 2)] * n)
            loop = slots_per_s(sync, sync_steps)
            print(f"| {codecs} | {n} | {vec:.0f} | {loop:.0f} | {vec / loop:.1f}x |", flush=True)
    if a.ppo_episodes:
        print("\n| level | s per PPO training episode (32 envs x 500 slots) | shipped ppo-l*: PPO episodes, wall s |\n"
              "|---|---|---|")
        for level in ("L1", "L2", "L3"):
            # PPO alone (no cloning first), over dpcm
            cfg = ppo.PPOConfig(level=level, episodes=a.ppo_episodes, eval_every=10**9, init="none", codecs="dpcm")
            out = Path(f"/tmp/scc-net-bench-rl-{level}")
            (out / "paper-multi" / agent_name(level, "dpcm", "none") / "agent.ckpt").unlink(missing_ok=True)
            t0 = time.perf_counter()
            ppo.train_rate(cfg, out, progress=False)
            per = (time.perf_counter() - t0) / a.ppo_episodes  # includes one held-out evaluation
            card = DEFAULT_MODELS / "paper-multi" / f"ppo-{level.lower()}" / "agent.json"
            shipped = "-"
            if card.is_file():
                c = json.loads(card.read_text())
                shipped = f"{c['config']['episodes']}, {c['wall_time_s']:.0f}"
            print(f"| {level} | {per:.1f} | {shipped} |", flush=True)


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
