"""Throughput of the batched torch simulator against a plain numpy one-episode loop.

What it measures: episode-slots per second (episodes stepped together x slots,
divided by wall time) of `scc_net.core.sim.rollout` with the `dpcm` codec under the
`equal` policy, for batches of B episodes stepped together, on two problems:
paper-multi at 4 bits per slot (1 bit per latent element per sensor; noise on a
fixed schedule, so all episodes share their covariances) and paper-single at 6
(2 bits per element; Markov noise, every episode its own covariances). The pure
simulator runs with hash_codewords=False; one extra row (B = 64 by default, the
smallest batch of at least 64) turns codeword packing/hashing on, as `scc-net sim`
does. The baseline is the plain numpy closed loop of tests/reference.py on the
same problem (one episode at a time, same tapes, same rate schedule). Noise
tapes are drawn before the clock starts; each timed run follows a short
warm-up. The ratio column is torch episode-slots/s divided by numpy's.

Large batches use fewer slots (slots x B is capped by --max-work) so the
script stays within a few minutes on 2 cores; episode-slots/s normalizes.
The numbers are wall-clock and sensitive to other load on the machine: the
1-minute load average is printed with them. numpy's BLAS runs single-threaded
(OPENBLAS_NUM_THREADS=1 unless set in the environment): its matrices are 20 x 20
at most, and idle BLAS threads on a busy machine make each tiny LAPACK call cost
milliseconds. On a busy 2-core machine --threads 1 is likewise far faster for torch
than the default 2 (OpenMP threads spin against the other load).

    python bench/sim.py [--slots 200] [--batches 1,64,1024] [--threads 2] [--presets paper-multi,paper-single] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads its BLAS; see the docstring

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # for tests.reference

from scc_net.core.rng import draw_tapes  # noqa: E402
from scc_net.core.scenario import load  # noqa: E402
from scc_net.rate.assemble import build  # noqa: E402
from scc_net.core.sim import rollout  # noqa: E402
from tests.reference import equal_schedule, run_episode  # noqa: E402

SCHEME, SEED = "dpcm", 0
# paper-multi: noise on a fixed schedule, so under `equal` every episode shares its covariances
# (`rows.per_distinct_row` computes them once per slot); paper-single: Markov noise, every
# episode its own covariances, the general case.
PROBLEMS = {"paper-multi": 4.0, "paper-single": 6.0}  # preset -> budget, bits per slot
WARMUP_SLOTS = 5


def slots_for(batch: int, slots: int, max_work: int) -> int:
    return max(10, min(slots, max_work // batch))


def time_torch(scn, budget: float, batch: int, slots: int, hashing: bool) -> dict:
    sys_, pol = build(scn, SCHEME, budget=budget)
    tapes = draw_tapes(scn, SEED, batch, slots)
    rollout(sys_, pol, draw_tapes(scn, SEED, batch, WARMUP_SLOTS), WARMUP_SLOTS, hash_codewords=hashing)
    t0 = time.perf_counter()
    ro = rollout(sys_, pol, tapes, slots, hash_codewords=hashing)
    wall = time.perf_counter() - t0
    return {"impl": "torch", "batch": batch, "slots": slots, "hash": hashing, "wall_s": wall,
            "eps_per_s": batch * slots / wall, "cost": float(ro.cost.mean()), "cost_ep0": float(ro.cost[0])}


def time_numpy(scn, budget: float, episodes: int, slots: int) -> dict:
    tapes = draw_tapes(scn, SEED, episodes, slots)
    rates = equal_schedule([s.n_z for s in scn.sensors], budget, slots)
    run_episode(scn, tapes, 0, WARMUP_SLOTS, SCHEME, rates)
    t0 = time.perf_counter()
    costs = [run_episode(scn, tapes, e, slots, SCHEME, rates)["cost"] for e in range(episodes)]
    wall = time.perf_counter() - t0
    return {"impl": "numpy", "batch": 1, "episodes": episodes, "slots": slots, "hash": False, "wall_s": wall,
            "eps_per_s": episodes * slots / wall, "cost": float(np.mean(costs)), "cost_ep0": float(costs[0])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("--slots", type=int, default=200, help="slots per episode (large batches: capped by --max-work)")
    ap.add_argument("--batches", default="1,64,1024", help="comma-separated batch sizes B (default 1,64,1024)")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    ap.add_argument("--max-work", type=int, default=102_400,
                    help="cap on B x slots per timed run (default 102400: 100 slots at B = 1024)")
    ap.add_argument("--numpy-episodes", type=int, default=2, help="episodes of the numpy loop (default 2)")
    ap.add_argument("--presets", default=",".join(PROBLEMS), help="problems to time (default: %(default)s)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON instead of tables")
    a = ap.parse_args(argv)
    batches = [int(b) for b in a.batches.split(",") if b.strip()]
    if not batches or min(batches) < 1 or a.slots < 1:
        ap.error("--batches: positive integers; --slots: positive")
    torch.set_num_threads(a.threads)
    presets = [p for p in a.presets.split(",") if p]
    if unknown := [p for p in presets if p not in PROBLEMS]:
        ap.error(f"--presets: unknown {', '.join(unknown)} (expected {', '.join(PROBLEMS)})")
    results = [bench(load(p), PROBLEMS[p], batches, a) for p in presets]
    if a.json:
        print(json.dumps(results, indent=2))
        return 0
    for info in results:
        rows = info["rows"]
        print(f"{info['problem']}; torch {info['torch']} ({a.threads} threads), numpy {info['numpy']} "
              f"(OpenBLAS threads {info['openblas_threads']}), {info['cpus']} CPUs, load avg {info['loadavg_1min']}")
        print(f"{'impl':<6} {'B':>5} {'slots':>5} {'hash':>4} {'wall s':>8} {'ep-slots/s':>11} {'x numpy':>8} {'mean cost':>10}")
        for r in rows:
            b = f"{r['batch']}" if r["impl"] == "torch" else f"1x{r['episodes']}"
            print(f"{r['impl']:<6} {b:>5} {r['slots']:>5} {'on' if r['hash'] else 'off':>4} {r['wall_s']:>8.2f} "
                  f"{r['eps_per_s']:>11.0f} {r['ratio_vs_numpy']:>8.2f} {r['cost']:>10.3f}")
        print("mean cost: over each row's own episodes (0..B-1).", end=" ")
        if info["check_ep0_rel_diff"] is not None:
            print(f"Episode 0, torch vs numpy: max relative cost difference {info['check_ep0_rel_diff']:.1e}.\n")
        else:
            print("\n")
    return 0


def bench(scn, budget: float, batches: list[int], a) -> dict:
    rows = [time_numpy(scn, budget, a.numpy_episodes, a.slots)]
    for b in batches:
        rows.append(time_torch(scn, budget, b, slots_for(b, a.slots, a.max_work), hashing=False))
    hb = min([b for b in batches if b >= 64], default=max(batches))
    rows.append(time_torch(scn, budget, hb, slots_for(hb, a.slots, a.max_work), hashing=True))
    base = rows[0]["eps_per_s"]
    for r in rows:
        r["ratio_vs_numpy"] = r["eps_per_s"] / base
    info = {
        "problem": f"{scn.name} ({scn.noise.model} noise), {SCHEME}, equal policy, budget {budget:g} bits/slot",
        "torch": torch.__version__, "numpy": np.__version__, "threads": a.threads,
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"), "cpus": os.cpu_count(),
        "machine": platform.processor() or platform.machine(), "loadavg_1min": round(os.getloadavg()[0], 2),
    }
    same = [r for r in rows[1:] if r["slots"] == rows[0]["slots"]]  # same episode 0, same slots
    info["check_ep0_rel_diff"] = (max(abs(r["cost_ep0"] - rows[0]["cost_ep0"]) for r in same) / abs(rows[0]["cost_ep0"])
                                  if same else None)
    return {**info, "rows": rows}


if __name__ == "__main__":
    raise SystemExit(main())
