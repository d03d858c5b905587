"""`scc-net compare`: its parser (defaults from `study.compare.CompareConfig`) and the command."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scc_net.study.compare import CompareConfig

D = CompareConfig()


def add_compare_parser(subparsers) -> argparse.ArgumentParser:
    from scc_net.core.scenario import PRESETS
    from scc_net.study.executor import add_executor_args

    p = subparsers.add_parser("compare", help="schemes x policies x rates or budgets on any scenario: a table "
                              "with the paired excess over uc, the bits to the bound, and a figure", description=(
        "Evaluate uc and every scheme at every rate (fixed policy, r bits per latent element) or, with --budgets, "
        "every scheme under every policy at every budget (bits per slot over all sensors), each on episodes "
        "0..E-1 of one seed so that costs pair with uc's. Writes <out>/compare.md, .json, .csv (every metric, the "
        "paired excess over uc with its standard error, the bits to the rate-cost bound) and compare.png (cost "
        "against bits per slot, the bound J_lb(R) and the data-rate theorem's minimum as a vertical line). "
        "Points are kept as they finish: --resume continues a stopped run."))
    p.add_argument("--scenario", default=D.scenario, metavar="NAME|FILE",
                   help=f"preset ({', '.join(PRESETS)}) or a TOML file (default: %(default)s)")
    p.add_argument("--schemes", default=",".join(D.schemes), metavar="A,B", help="codec schemes (default: %(default)s)")
    p.add_argument("--policies", default=None, metavar="P,Q",
                   help="rate policies, with --budgets (default: equal; with --rates the fixed policy)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rates", default=",".join(map(str, D.rates)), metavar="1,2",
                   help="bits per latent element per sensor, fixed policy (default: %(default)s)")
    g.add_argument("--budgets", default=None, metavar="2,4", help="bits per slot over all sensors, for --policies")
    p.add_argument("--episodes", type=int, default=D.episodes, help="episodes per point (default: %(default)s)")
    p.add_argument("--slots", type=int, default=None, help="slots per episode (default: the scenario's)")
    p.add_argument("--seed", type=int, default=D.seed, help="the noise's seed: every point runs its episodes 0..E-1 "
                   "(default: %(default)s)")
    p.add_argument("--models", type=Path, default=None, metavar="DIR", help="checkpoints of learned schemes")
    p.add_argument("--out", type=Path, default=D.out, metavar="DIR", help="output folder (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=2, metavar="N", help="local worker processes (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_args(p)
    return p


def config_of(a: argparse.Namespace) -> CompareConfig:
    from scc_net.study.compare import parse_list

    budgets = parse_list(a.budgets, float, "--budgets") if a.budgets is not None else ()
    policies = tuple(x for x in (a.policies or ("equal" if budgets else "fixed")).split(",") if x)
    if budgets and "fixed" in policies:
        raise ValueError("--policies: fixed takes --rates, not --budgets")
    if not budgets and policies != ("fixed",):
        raise ValueError("--policies: with --rates the policy is fixed; give --budgets for other policies")
    return CompareConfig(scenario=a.scenario, schemes=tuple(x for x in a.schemes.split(",") if x), policies=policies,
                         rates=() if budgets else parse_list(a.rates, int, "--rates"), budgets=budgets,
                         episodes=a.episodes, slots=a.slots, seed=a.seed, models=a.models, out=a.out)


def cmd_compare(a: argparse.Namespace) -> int:
    from scc_net.study.compare import compare
    from scc_net.study.executor import executor_from_args

    res = compare(config_of(a), executor_from_args(a), a.resume, not a.no_progress)
    print((a.out / "compare.md").read_text(), end="")
    print(f"compare: wrote {a.out}/compare.md, .json, .csv and .png in {res['wall_s']:.1f} s", file=sys.stderr)
    return 0
