"""The paper presets' codewords: 13 `scc-net sim` cases (every classical and learned family, fixed rates,
budgets and agents), each one's codewords_sha256 and LQR cost on 4 episodes of 60 slots.

    python bench/codewords.py [--save FILE] [--against FILE]

--save writes them as JSON; --against compares with such a file (from another commit, on the same
machine: codewords of raw floats, uc's among them, differ in their last bits across BLAS kernels)
and exits 1 on any difference: the codewords compared exactly, the cost within a relative 1e-9. Before
and after a change that must keep every codeword (issue 30: the scenes of objects), `--save` on the old
tree and `--against` on the new.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CASES = [
    "--scenario paper-single --scheme uc --rate 2",
    "--scenario paper-single --scheme dpcm --rate 2",
    "--scenario paper-single --scheme pca --rate 3",
    "--scenario paper-single --scheme gru-l3 --rate 2",
    "--scenario paper-single --scheme kgru-l3 --rate 1",
    "--scenario paper-multi --scheme dpcm --budget 6",
    "--scenario paper-multi --scheme dpcm-alloc --budget 4",
    "--scenario paper-multi --scheme dpcm-alloc-l2 --policy greedy-l2 --budget 4",
    "--scenario paper-multi --scheme sdp-dpcm --rate 1",
    "--scenario paper-multi --scheme kgru-l3 --policy greedy-l3 --budget 4",
    "--scenario paper-multi --policy ppo-l3 --budget 4",
    "--scenario paper-multi --scheme kgru-l2 --policy ppo-l2 --budget 8",
    "--scenario paper-single --scheme kae-l2 --rate 3",
]


def run(case: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "scc_net", "sim", *case.split(), "--episodes", "4", "--slots", "60",
                          "--json", "--no-progress", "--no-paired"], capture_output=True, text=True, check=True)
    d = json.loads(out.stdout)
    return {"codewords_sha256": d["codewords_sha256"], "lqr_cost": d["lqr_cost"]}


COST_RTOL = 1e-9  # the cost is a float: a change of the order of rounding leaves it within this


def _compare(ref: dict | None, got: dict) -> str:
    """'same  ' (the same codewords, the cost within COST_RTOL), or 'DIFF  ' with what differs."""
    if ref is None or ref["codewords_sha256"] != got["codewords_sha256"]:
        return "DIFF  "
    if abs(ref["lqr_cost"] - got["lqr_cost"]) > COST_RTOL * abs(ref["lqr_cost"]):
        return f"DIFF (cost was {ref['lqr_cost']:.6g})  "
    return "same  "


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--save", type=Path, metavar="FILE")
    ap.add_argument("--against", type=Path, metavar="FILE")
    a = ap.parse_args()
    ref = json.loads(a.against.read_text()) if a.against else {}
    got, bad = {}, 0
    for case in CASES:
        got[case] = run(case)
        same = "" if not ref else _compare(ref.get(case), got[case])
        bad += same.startswith("DIFF")
        print(f"{same}{got[case]['codewords_sha256'][:16]}  {got[case]['lqr_cost']:10.4f}  {case}", flush=True)
    if a.save:
        a.save.write_text(json.dumps(got, indent=1) + "\n")
    if ref:
        print(f"{len(CASES) - bad} of {len(CASES)} the same as {a.against}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
