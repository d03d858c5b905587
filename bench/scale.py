"""Slot time of the batched simulator against the scene's size: n_x (8, 28, 64) and sensors S (1, 6, 32).

Scenes made here: n_x / 4 planar double integrators (the first controlled, the others autonomous under their
own LQR), S sensors of n_y = 12 rows each seeing the whole scene (C drawn as the paper's), N_z = 1, dpcm
under the equal policy at one bit per sensor and slot. For each (n_x, S) it prints milliseconds per slot at
B = 1 and per episode-slot at B = 64 (episodes stepped together), after a short warm-up; numbers, not
assertions, wall-clock on this machine (the 1-minute load average is printed with them).

    python bench/scale.py [--slots 40] [--nx 8,28,64] [--sensors 1,6,32] [--batch 64] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import torch

from scc_net.core import scenario
from scc_net.core.rng import draw_tapes
from scc_net.core.sim import rollout
from scc_net.rate.assemble import build


def scene(n_x: int, S: int) -> scenario.Scenario:
    objects = [{"name": f"v{i}", "controlled": i == 0, "dynamics": "double-integrator", "reference": "free",
                "x0": [0.0, 0.0, 1.0, 0.0]} for i in range(n_x // 4)]
    sensors = [{"c_seed": s, "n_y": 12, "n_z": 1} for s in range(S)]
    return scenario.parse({"name": f"scale-{n_x}-{S}", "slots": 500, "objects": objects, "sensors": sensors,
                           "noise": {"model": "markov", "good": 1.0, "bad": 30.0}})


def slot_ms(scn: scenario.Scenario, B: int, slots: int) -> float:
    """Milliseconds per episode-slot of `rollout` (dpcm, equal at S bits per slot), tapes drawn beforehand."""
    sys_, pol = build(scn, "dpcm", "equal", budget=float(scn.S))
    warm = draw_tapes(scn, 1, B, 3)
    rollout(sys_, pol, warm, 3, hash_codewords=False)
    tapes = draw_tapes(scn, 0, B, slots)
    t0 = time.perf_counter()
    rollout(sys_, pol, tapes, slots, hash_codewords=False)
    return 1e3 * (time.perf_counter() - t0) / (slots * B)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slots", type=int, default=40)
    ap.add_argument("--nx", default="8,28,64")
    ap.add_argument("--sensors", default="1,6,32")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default: 1, see bench/sim.py)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = []
    for n_x in (int(v) for v in a.nx.split(",")):
        for S in (int(v) for v in a.sensors.split(",")):
            scn = scene(n_x, S)
            rows.append({"n_x": n_x, "S": S, "ms_per_slot_B1": slot_ms(scn, 1, a.slots),
                         f"ms_per_episode_slot_B{a.batch}": slot_ms(scn, a.batch, a.slots)})
            if not a.json:
                r = rows[-1]
                print(f"n_x {n_x:3d}  S {S:3d}:  B = 1 {r['ms_per_slot_B1']:8.2f} ms/slot   "
                      f"B = {a.batch} {r[f'ms_per_episode_slot_B{a.batch}']:8.3f} ms/episode-slot", flush=True)
    load = round(os.getloadavg()[0], 2)
    if a.json:
        print(json.dumps({"rows": rows, "slots": a.slots, "loadavg_1min": load}))
    else:
        print(f"(dpcm, equal at S bits per slot, {a.slots} slots; 1-minute load average {load})")


if __name__ == "__main__":
    main()
