"""What a fixed-rate quantizer loses to the rate-distortion function: `python bench/quantizer_gap.py`.

The bound (`scc-net bound`) is directed information: it prices a unit-variance Gaussian coefficient
described at b bits by its rate-distortion function, D(b) = 2^(−2b). A code that must put exactly b
bits on the wire every slot, with no delay, quantizes instead. For each b this prints the MSE on
N(0, 1) (b = 1, 2, 3) of scc-net's uniform quantizer (`quantize.gauss_step`, the classical codes' and the
Kalman-aided ones' grid), of the best scalar quantizer (Lloyd-Max) and of the best 3-dimensional
vector quantizer with 2^(3b) cells (three coefficients quantized jointly, as one slot of paper-single's
N_z = 3 could be), each found by Lloyd's algorithm on Gaussian draws, and the bits per coefficient each
loses: ½ log₂(D / D(b)), the extra rate the bound would need for the same error (the MSEs found on
draws carry a sampling error of about 0.001).

Then, from `docs/compression/compression.json` (`scc-net reproduce compression`), the measured bits to
the L3 bound of sdp-dpcm and kgru-l3 at 3 and 6 bits per slot (N_z = 3 coefficients at 1 and 2 bits) next
to 3 × the per-coefficient loss: the part of the distance to the bound that the quantizer alone explains.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.core.quantize import gauss_step  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def lloyd(x: torch.Tensor, k: int, iters: int) -> float:
    """MSE per dimension of Lloyd's algorithm (k-means) with k cells on the draws x (n, d)."""
    c = x[torch.randperm(len(x))[:k]].clone()
    for _ in range(iters):
        a = torch.cdist(x, c).argmin(1)
        n = torch.bincount(a, minlength=k).unsqueeze(1).to(x.dtype)
        c = torch.where(n > 0, torch.zeros_like(c).index_add_(0, a, x) / n.clamp(min=1), c)
    return float(((x - c[torch.cdist(x, c).argmin(1)]) ** 2).sum(1).mean()) / x.shape[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=200_000, help="Gaussian draws per quantizer (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--results", type=Path, default=ROOT / "docs/compression/compression.json")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    loss = {}
    print("bits b | RD 2^-2b | uniform (bits lost) | Lloyd-Max (bits lost) | 3-D VQ (bits lost)")
    for b in (1, 2, 3):  # 3: one coefficient with a whole 3-bit slot (its 3-D VQ, 512 cells, is not run)
        rd = 2.0 ** (-2 * b)
        uni = gauss_step(b)[1]
        lm = lloyd(torch.randn(args.draws, 1, dtype=torch.float64), 2**b, 100)
        vq = lloyd(torch.randn(args.draws, 3, dtype=torch.float64), 2 ** (3 * b), 60) if b < 3 else math.nan
        lost = {k: 0.5 * math.log2(v / rd) for k, v in (("uniform", uni), ("lloyd", lm), ("vq3", vq))}
        loss[b] = lost
        print(f"{b} | {rd:.4f} | {uni:.4f} ({lost['uniform']:.3f}) | {lm:.4f} ({lost['lloyd']:.3f}) | "
              + ("-" if b == 3 else f"{vq:.4f} ({lost['vq3']:.3f})"))
    if not args.results.is_file():
        print(f"(no {args.results}: run `scc-net reproduce compression --out docs/compression` for the measured side)")
        return
    rows = json.loads(args.results.read_text())["rows"]
    print("\nscheme | bits/slot | measured bits to the L3 bound | 3 x uniform loss | 3 x 3-D VQ loss")
    for scheme in ("sdp-dpcm", "kgru-l3"):
        for b in (1, 2):
            row = next(r for r in rows if r["scheme"] == scheme and r["bits_per_slot"] == 3 * b)
            btb = row.get("bits_to_bound")
            print(f"{scheme} | {3 * b} | {'-' if btb is None else f'{btb:.2f}'} | {3 * loss[b]['uniform']:.2f} | "
                  f"{3 * loss[b]['vq3']:.2f}")


if __name__ == "__main__":
    main()
