"""A (scheme, rate) grid on one scenario, every point on the same noise: the shape of a `compare` sweep.

`grid(out, ...)` evaluates uc and every scheme at every rate (`fixed` policy, r bits per latent element)
through `points.run_points`, so on any executor, resumable, and writes <out>/grid.json: each point's cost,
its paired excess over uc (same episodes), est and rec errors. The JSON holds no timing: the same
arguments give the same bytes whichever executor ran them. tests/test_sweep.py and bench/sweep.py run it;

    python -m scc_net.study.grid --out DIR [--schemes dpcm,kgru-l3] [--rates 1,2] [--jobs N | --ray [ADDRESS]]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

from scc_net.core.scenario import load
from scc_net.core.sim import evaluate
from scc_net.rate.assemble import build
from scc_net.study.executor import Executor, add_executor_args, executor_from_args
from scc_net.study.points import EVALUATION, run_points
from scc_net.study.reproduce import sem


def grid_point(p: tuple[str, int], scn, episodes: int, seed: int, models: Path | None, slots: int | None) -> dict:
    """One point: scheme at r bits per element (uc at 0), episodes 0..E-1 of seed's noise."""
    scheme, r = p
    ro = evaluate(*build(scn, scheme, None, rate=r, models=models), episodes, seed, slots)
    cost = ro.cost.numpy()
    return {"scheme": scheme, "rate": r, "bits_per_slot": float(ro.bits.sum(-1).mean()),
            "lqr_cost": float(cost.mean()), "lqr_cost_sem": sem(cost), "est_mse": float(ro.est.mean()),
            "rec_mse": float(ro.rec.mean()), "_cost": cost}


def grid_points(schemes: Sequence[str], rates: Sequence[int]) -> list[tuple[str, int]]:
    return [("uc", 0)] + [(s, int(r)) for s in schemes for r in rates]


def grid(out: Path, scenario: str = "paper-single", schemes: Sequence[str] = ("dpcm", "kgru-l3"),
         rates: Sequence[int] = (1, 2), episodes: int = 4, seed: int = 0, models: Path | None = None,
         slots: int | None = None, executor: Executor | int = 2, resume: bool = False, progress: bool = True,
         fn=grid_point, extra: dict | None = None) -> dict:
    """Evaluate the grid, write <out>/grid.json, return it (with `wall_s`, which the file leaves out). `fn`:
    the point function (grid_point, or one that wraps it and takes `extra`'s arguments too)."""
    if episodes < 2:
        raise ValueError("--episodes: expected at least 2 (standard errors need two)")
    scn = load(scenario)
    t0 = time.perf_counter()
    pts = grid_points(schemes, rates)
    rows = run_points("grid", pts, fn, {"scn": scn, "episodes": episodes, "seed": seed, "models": models,
                                        "slots": slots, **(extra or {})}, out, executor, resume=resume, progress=progress,
                      watch=(models,), needs=EVALUATION, desc="grid")
    uc = rows[0]["_cost"]
    for row in rows:
        ex = row.pop("_cost") - uc
        row |= {"lqr_cost_excess": float(ex.mean()), "lqr_cost_excess_sem": sem(ex)}
    res = {"scenario": scn.name, "episodes": episodes, "seed": seed, "slots": slots or scn.slots,
           "models": str(models) if models else "models/", "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "grid.json").write_text(json.dumps(res, indent=1) + "\n")
    return res | {"wall_s": time.perf_counter() - t0}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m scc_net.study.grid", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, metavar="DIR")
    ap.add_argument("--scenario", default="paper-single")
    ap.add_argument("--schemes", default="dpcm,kgru-l3", help="comma-separated (default: %(default)s)")
    ap.add_argument("--rates", default="1,2", help="bits per latent element, comma-separated (default: %(default)s)")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--slots", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", type=Path, default=None, metavar="DIR")
    ap.add_argument("--jobs", type=int, default=2, metavar="N")
    ap.add_argument("--no-progress", action="store_true")
    add_executor_args(ap)
    a = ap.parse_args(argv)
    from scc_net.study.grid import grid as run  # by its module's name, also under `python -m`: it keys the points
    try:
        res = run(a.out, a.scenario, a.schemes.split(","), [int(r) for r in a.rates.split(",")], a.episodes,
                   a.seed, a.models, a.slots, executor_from_args(a), a.resume, not a.no_progress)
    except (ValueError, RuntimeError) as e:
        print(f"scc-net: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("scc-net: interrupted", file=sys.stderr)
        return 130
    print(f"grid: wrote {a.out / 'grid.json'} in {res['wall_s']:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
