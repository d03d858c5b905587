"""Two schemes on the same noise, paired: `python bench/paired.py --a dpcm --b kgru-l1`.

`reproduce compression` reports each scheme's mean and its LQR excess over uncompressed (paired);
whether one code is below another on est_mse or rec_mse needs the paired difference and its
standard error, which this prints per budget: b − a for each metric, episode by episode, on
episodes 0..E−1 of `--seed` (the evaluation's own, `sim.evaluate`), under `equal` allocation.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.rate.policies import Equal  # noqa: E402
from scc_net.core.scenario import load  # noqa: E402
from scc_net.codecs.schemes import codecs_for  # noqa: E402
from scc_net.core.sim import System, evaluate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-multi")
    ap.add_argument("--a", default="dpcm", help="the reference scheme (default: dpcm)")
    ap.add_argument("--b", default="kgru-l1", help="the scheme compared with it (default: kgru-l1)")
    ap.add_argument("--budgets", default="2,4", help="bits per slot over all sensors (default: 2,4)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (default: 0, reproduce's)")
    args = ap.parse_args()
    scn = load(args.scenario)
    n_z = [s.n_z for s in scn.sensors]
    print(f"{args.scenario}, equal, {args.episodes} episodes of seed {args.seed}: {args.b} − {args.a}, paired")
    print("| budget | metric | " + args.a + " | " + args.b + " | difference ± sem |\n|---|---|---|---|---|")
    for R in (float(b) for b in args.budgets.split(",")):
        ro = {k: evaluate(System(scn, codecs_for(k, scn), budget=R), Equal(R, n_z), args.episodes, args.seed)
              for k in (args.a, args.b)}
        for name, key in (("lqr_cost", "cost"), ("est_mse", "est"), ("rec_mse", "rec")):
            a, b = (getattr(ro[k], key) for k in (args.a, args.b))
            a, b = (v.mean(-1) if v.dim() > 1 else v for v in (a, b))  # rec: mean over sensors, as reported
            d = (b - a).double()
            sem = float(d.std(correction=1)) / math.sqrt(len(d))
            print(f"| {R:g} | {name} | {float(a.mean()):.5g} | {float(b.mean()):.5g} | {float(d.mean()):+.4g} ± {sem:.2g} |")


if __name__ == "__main__":
    main()
