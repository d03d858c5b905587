"""What the scenario's downlink buys: `python bench/downlink.py [--episodes N] [--budgets 2,4,8,16] [--schemes ...]`.

On paper-multi with dpcm (and dpcm-alloc), each policy runs twice on the same held-out noise: once as the paper
has it (each sensor's code against its own local filter, the fusion adding the decoders' reports as independent)
and once with the downlink (every code against the fusion's own prior, so the fusion is exactly a centralized
Kalman filter of the quantized projections). Prints LQR cost, its excess over uncompressed (paired), the paired
difference downlink − local with its standard error, and the downlink's bits per slot.

`--ctl-nz N` is a what-if, not the paper's scenario: sensors 1-2 (the controlled vehicle's) get N_z = N, so that
dpcm sends N numbers a slot each; it shows how much of dpcm's distance to uncompressed control is its one number
per sensor per slot (what dpcm-alloc removes by splitting a sensor's bits over several directions).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.rate import assemble
from scc_net.core import scenario
from scc_net.core import sim  # noqa: E402

SEED = 7


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=64, help="held-out episodes per point (default: %(default)s)")
    ap.add_argument("--budgets", default="2,4,8,16", help="bits per slot R (default: %(default)s)")
    ap.add_argument("--policies", default="equal,greedy-l2,greedy-l3", help="(default: %(default)s)")
    ap.add_argument("--schemes", default="dpcm,dpcm-alloc", help="(default: %(default)s)")
    ap.add_argument("--ctl-nz", type=int, default=None, metavar="N",
                    help="what-if: N_z = N on sensors 1-2 (default: the preset's 1)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    local = scenario.load("paper-multi")
    if a.ctl_nz is not None:
        local = dataclasses.replace(local, sensors=[dataclasses.replace(s, n_z=a.ctl_nz) if i < 2 else s
                                                    for i, s in enumerate(local.sensors)])
    down = dataclasses.replace(local, downlink=True)
    uc_sys, uc_pol = assemble.build(local, "uc", rate=0)
    uc = sim.evaluate(uc_sys, uc_pol, a.episodes, SEED).cost
    what_if = f", N_z = {a.ctl_nz} on sensors 1-2" if a.ctl_nz is not None else ""
    print(f"paper-multi{what_if}, {a.episodes} episodes of {local.slots} slots; uc {float(uc.mean()):.2f}\n")
    print("| codecs | policy | R | local | downlink | excess local | excess downlink | downlink − local "
          "| downlink bits/slot |")
    print("|---|---|---|---|---|---|---|---|---|")
    sem = lambda d: float(d.std()) / math.sqrt(len(d))  # noqa: E731  (torch: unbiased)
    for scheme, policy in ((s, p) for s in a.schemes.split(",") for p in a.policies.split(",")):
        for R in map(float, a.budgets.split(",")):
            ro = {}
            for scn in (local, down):
                system, pol = assemble.build(scn, scheme, policy=policy, budget=R)
                ro[scn.downlink] = sim.evaluate(system, pol, a.episodes, SEED)
            c0, c1 = ro[False].cost, ro[True].cost
            d = c1 - c0
            print(f"| {scheme} | {policy} | {R:g} | {float(c0.mean()):.2f} | {float(c1.mean()):.2f} "
                  f"| {float((c0 - uc).mean()):.2f} ± {sem(c0 - uc):.2f} | {float((c1 - uc).mean()):.2f} ± {sem(c1 - uc):.2f} "
                  f"| {float(d.mean()):+.2f} ± {sem(d):.2f} | {float(ro[True].downlink.mean()):.1f} |", flush=True)


if __name__ == "__main__":
    main()
