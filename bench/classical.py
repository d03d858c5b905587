"""The classical codecs on a preset: lqr_cost / est_mse / rec_mse for uc, none, pca and dpcm at r = 1..6.

    python bench/classical.py [--scenario paper-single] [--episodes 200] [--seed 0] [--json]

Every scheme runs on the same noise realizations (the same seed streams), so
differences between rows are the codecs', not the noise's. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import time

from scc_net.cli.main import _parser
from scc_net.cli.simulate import run_sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-single")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rates", default="1,2,3,4,5,6")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rows = [("uc", None), ("none", None)] + [(s, int(r)) for s in ("pca", "dpcm") for r in a.rates.split(",")]
    out = []
    for scheme, r in rows:
        t0 = time.time()
        argv = ["sim", "--scenario", a.scenario, "--scheme", scheme, "--episodes", str(a.episodes),
                "--seed", str(a.seed), "--no-progress", "--rate", str(r if r is not None else 0)]
        m = run_sim(_parser().parse_args(argv))
        m.update(rate=r, wall_s=round(time.time() - t0, 1))
        out.append(m)
    if a.json:
        print(json.dumps(out))
        return
    print(f"{a.scenario}, {a.episodes} episodes x {out[0]['slots']} slots, seed {a.seed}\n")
    print("| scheme | r | bits/slot | lqr_cost (± sem) | est_mse | rec_mse |")
    print("|---|---|---|---|---|---|")
    for m in out:
        r = "-" if m["rate"] is None else m["rate"]
        print(f"| {m['scheme']} | {r} | {m['bits_per_slot']:.0f} | {m['lqr_cost']:.2f} ± {m['lqr_cost_sem']:.2f} "
              f"| {m['est_mse']:.3f} | {m['rec_mse']:.3f} |")


if __name__ == "__main__":
    main()
