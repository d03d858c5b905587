"""`scc-net reproduce compression|rate`: the paper's results (`scc_net.study.reproduce`, `reproduce_rate`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scc_net.study.executor import add_executor_args, executor_from_args
from scc_net.study.reproduce import claims_md, compression


def add_reproduce_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("reproduce", help="reproduce the paper's results (compression, rate)", description=(
        "compression: evaluate uc, none, pca, dpcm, dpcm-alloc(-l1, -l2), sdp-dpcm(-l2), the paper's AE / GRU-AE "
        "and the Kalman-aided kAE / kGRU-AE at L1-L3 at 3..18 bits per slot on paper-single, and dpcm, "
        "dpcm-alloc(-l1, -l2), sdp-dpcm(-l2), gru-l* and kgru-l* "
        "on paper-multi under equal allocation at budgets 2..16, every scheme on the same noise, and write the "
        "tables, the claims check and the figures. "
        "rate: evaluate uc, equal and greedy-l1..3 (over dpcm, dpcm-alloc and each level's kgru codecs), the PPO "
        "agents (over each level's kgru codecs and over dpcm), "
        "their clones of greedy before PPO (bc-*) and the paper's recipe (ppo-scratch-*) on paper-multi at "
        "budgets 2..16 bits per slot, and write the table (with each point's distance to the bound in bits), "
        "the allocation table at R = 4, the claims check and the figure with the bound. "
        "--retrain first retrains every shipped model of that result (the commands in scc_net/study/shipped.py) "
        "into <out>/models, each chain a task of the same executor (--jobs or --ray)."))
    p.add_argument("what", choices=("compression", "rate"))
    p.add_argument("--out", type=Path, default=Path("recordings/reproduce"), metavar="DIR",
                   help="output folder (default: %(default)s)")
    p.add_argument("--models", type=Path, default=None, metavar="DIR", help="checkpoints (default: the shipped models/)")
    p.add_argument("--retrain", action="store_true", help="retrain every codec first (into <out>/models)")
    p.add_argument("--jobs", type=int, default=2, metavar="N",
                   help="parallel processes for evaluation points and --retrain chains (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=None, metavar="E",
                   help="episodes per point (default: compression 200, rate 64)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (default: %(default)s)")
    p.add_argument("--policy", action="append", default=[], metavar="P",
                   help="rate: also evaluate this policy with dpcm at every budget, e.g. your own "
                        "package.module:ClassName (repeatable)")
    p.add_argument("--no-progress", action="store_true")
    add_executor_args(p)  # --ray [ADDRESS], --ray-code, --ray-dashboard, --resume (scc_net/study/executor.py)
    return p


def cmd_reproduce(args: argparse.Namespace) -> int:
    if args.episodes is None:
        args.episodes = 200 if args.what == "compression" else 64
    if args.episodes < 2:
        raise ValueError("--episodes: expected at least 2 (standard errors need two)")
    if args.policy and args.what != "rate":
        raise ValueError("--policy: only for `reproduce rate`")
    models, executor = args.models, executor_from_args(args)
    if args.retrain:
        from scc_net.study.shipped import run_chains, run_rate
        models = args.out / "models"
        wall = run_chains(models, "paper", executor, progress=not args.no_progress) if args.what == "compression" \
            else run_rate(models, executor, scratch=True, progress=not args.no_progress)
        print(f"reproduce: retrained the {args.what} models into {models} in {wall:.0f} s", file=sys.stderr)
    if args.what == "rate":
        from scc_net.study.reproduce_rate import claims_md as rate_claims_md
        from scc_net.study.reproduce_rate import rate
        res = rate(args.out, models, args.episodes, args.seed, progress=not args.no_progress, jobs=args.jobs,
                   extra=tuple(args.policy), executor=executor, resume=args.resume)
        sys.stdout.write(rate_claims_md(res["claims"]))
        print(f"reproduce: wrote {args.out}/rate.{{json,md,png}}, allocation.md, claims.md in {res['wall_s']:.0f} s",
              file=sys.stderr)
        return 0
    res = compression(args.out, models, args.episodes, args.seed, progress=not args.no_progress, jobs=args.jobs,
                      executor=executor, resume=args.resume)
    sys.stdout.write(claims_md(res["claims"]))
    print(f"reproduce: wrote {args.out}/compression.{{json,md,png}}, claims.md, trajectories.png "
          f"in {res['wall_s']:.0f} s", file=sys.stderr)
    return 0
