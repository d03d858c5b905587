"""Where `replay --verify`'s float tolerance comes from: `python bench/verify_tolerance.py [FILE.mcap]`.

Another machine's BLAS and MKL kernels sum in another order, so each floating-point operation of the
fusion's slot can round differently: a relative change of up to about n·u in an n-term product (u = 2⁻⁵³,
n = 8 states), amplified by the conditioning of what the Kalman update solves. The filter feeds each
slot's x̂ and Σ into the next, so what matters is how a small change to its state grows over the run.

This measures both on a recording (default: the shipped sample):
1. the conditioning along the run: the largest κ(Σ) and κ(C Σ Cᵀ + W) of the fusion's update;
2. the filter's amplification G: the fusion's state is perturbed by a relative δ at the end of every
   slot (random signs, δ = 1e-12, well above any kernel's rounding so that it dominates), and G is the
   largest relative change of the recomputed ŷ, x̂, Σ, u over δ;
3. the predicted drift between machines, G · n · u · κ(C Σ Cᵀ + W), against `replay.RTOL`, and the
   drift that this machine's recomputation actually has against the record (0 on the machine that made it).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.emulator import fusion
from scc_net.record import recording
from scc_net.record import replay  # noqa: E402
from scc_net.core.provenance import describe, machine, same_machine  # noqa: E402

U = 2.0 ** -53
DELTA = 1e-12


def perturbed_end(delta: float, conds: list[tuple[float, float]], rng: np.random.Generator):
    """FusionCentre.end, then the state nudged by a relative delta (and the conditioning noted)."""
    real = fusion.FusionCentre.end

    def end(self, u):
        real(self, u)
        P = self.P_prior[0].numpy()
        W = np.diag(self.var[self.t][0].numpy().repeat([c.n_y for c in self.sys.codecs]))
        C = np.vstack([c.numpy() for c in self.sys.C])
        conds.append((np.linalg.cond(P), np.linalg.cond(C @ P @ C.T + W)))
        if delta:
            nudge = lambda a: a * (1 + delta * torch.as_tensor(rng.choice([-1.0, 1.0], a.shape)))
            self.x_prior = nudge(self.x_prior)
            M = nudge(self.P_prior)
            self.P_prior = (M + M.transpose(-1, -2)) / 2

    return end


def run(path: Path, delta: float) -> tuple[dict, list[tuple[float, float]]]:
    conds: list[tuple[float, float]] = []
    saved = fusion.FusionCentre.end
    fusion.FusionCentre.end = perturbed_end(delta, conds, np.random.default_rng(0))
    try:
        return replay.verify(recording.Stream(path), rtol=1.0), conds
    finally:
        fusion.FusionCentre.end = saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file", nargs="?", type=Path, default=recording.SAMPLES / "paper-multi-dpcm-b6.mcap")
    args = ap.parse_args()
    rec = recording.Stream(args.file)
    made = rec.metadata.get("machine", {})
    here = machine()
    base, conds = run(args.file, 0.0)
    nudged, _ = run(args.file, DELTA)
    k_p, k_s = (max(c[i] for c in conds) for i in (0, 1))
    gain = nudged["max_rel_diff"] / DELTA
    n = 8
    predicted = gain * n * U * k_s
    print(f"recording: {args.file} ({base['slots_checked']} slots), made on {describe(made) if made else 'an unnamed machine'}")
    print(f"this machine: {describe(here)} ({'the same kernels' if made and same_machine(made, here) else 'other kernels'})")
    print(f"conditioning over the run: max κ(Σ) = {k_p:.3g}, max κ(C Σ Cᵀ + W) = {k_s:.3g}")
    print(f"amplification: a relative {DELTA:g} on the fusion's state every slot moves the recomputed floats by "
          f"{nudged['max_rel_diff']:.3g} of 1 + |x|: G = {gain:.3g}")
    print(f"predicted drift between kernels: G · n · u · κ = {gain:.3g} · {n} · {U:.3g} · {k_s:.3g} = {predicted:.3g}")
    print(f"drift measured here against the record: {base['max_rel_diff']:.3g} of 1 + |x| (max |Δ| {base['max_abs_diff']:.3g})")
    print(f"tolerance: replay.RTOL = {replay.RTOL:g}, {replay.RTOL / max(predicted, base['max_rel_diff'], 1e-300):.3g}× "
          f"the larger of the two; a damaged float at 1e-6 is {1e-6 / replay.RTOL:.0f}× above it")


if __name__ == "__main__":
    main()
