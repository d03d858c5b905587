"""The executors side by side: `python bench/sweep.py [--episodes E]`.

Runs the same 16-point `compare` (uc, and dpcm, kgru-l3 and gru-l3 at r = 1..5 on paper-single, every point
on the same noise) with `--jobs 1`, `--jobs 2` and a local `--ray` (2 CPUs), and prints each wall time,
whether the three compare.json files are the same bytes, and Ray's overhead per task:
64 empty tasks through the same executor loop, and the sweep's Ray wall time against the pool's. The whole
bench runs in a network namespace with only loopback up (`unshare -rn`), as the tests do.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.study.executor import LocalPool, RayExecutor, loopback_namespace  # noqa: E402
from scc_net.study.compare import CompareConfig, compare  # noqa: E402

SCHEMES = ("dpcm", "kgru-l3", "gru-l3")
RATES = (1, 2, 3, 4, 5)
EMPTY = 64


def empty_tasks(ex) -> float:
    """Seconds per task of EMPTY tasks that do nothing (abs of an int), after a warm-up round."""
    ex.run(abs, list(range(8)), progress=False)
    t0 = time.perf_counter()
    ex.run(abs, list(range(EMPTY)), progress=False)
    return (time.perf_counter() - t0) / EMPTY


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8, help="episodes per point (default: %(default)s)")
    a = ap.parse_args()
    if os.environ.get("SCC_NET_BENCH_NETNS") != "1":
        argv = loopback_namespace([sys.executable, *sys.argv])
        if argv is None:
            sys.exit("bench/sweep.py: cannot make a network namespace with only loopback up (unshare -rn): Ray is "
                     "not started outside one")
        sys.exit(subprocess.run(argv, env={**os.environ, "SCC_NET_BENCH_NETNS": "1"}).returncode)
    npts = 1 + len(SCHEMES) * len(RATES)
    print(f"load average {os.getloadavg()[0]:.1f} at the start (this machine has {os.cpu_count()} cores)")
    print(f"{npts} points (uc; {', '.join(SCHEMES)} at r = {RATES[0]}..{RATES[-1]}) on paper-single, "
          f"{a.episodes} episodes x 500 slots each; one thread a task")
    walls, outs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, make in (("--jobs 1", lambda: LocalPool(1)), ("--jobs 2", lambda: LocalPool(2)),
                           ("--ray", lambda: RayExecutor(None, num_cpus=2, quiet=True))):
            ex = make()
            start = 0.0
            if isinstance(ex, RayExecutor):
                t0 = time.perf_counter()
                ex.connect()
                start = time.perf_counter() - t0
            out = Path(tmp) / name.strip("-").replace(" ", "")
            t0 = time.perf_counter()
            compare(CompareConfig(scenario="paper-single", schemes=SCHEMES, rates=RATES, episodes=a.episodes, out=out),
                    ex, progress=False)
            walls[name] = time.perf_counter() - t0
            outs[name] = (out / "compare.json").read_bytes()
            recs = [json.loads(p.read_text()) for p in (out / "points" / "compare").glob("*.json")]
            secs = [r["seconds"] for r in recs]
            rss = max(r["max_rss_mb"] for r in recs)
            extra = f"   + {start:.1f} s to start the local instance" if start else ""
            print(f"{name:<9} wall {walls[name]:6.1f} s   points {statistics.mean(secs):.2f} s mean, "
                  f"{max(secs):.2f} s max; worker peak RSS {rss:.0f} MiB{extra}", flush=True)
            if isinstance(ex, RayExecutor):
                ray_task = empty_tasks(ex)
        pool_task = empty_tasks(LocalPool(2))
    same = len(set(outs.values())) == 1
    print(f"the three compare.json files are the same bytes: {'yes' if same else 'NO'}")
    print(f"overhead per task ({EMPTY} empty tasks, 2 workers): pool {pool_task * 1e3:.2f} ms, "
          f"ray {ray_task * 1e3:.2f} ms")
    print(f"the sweep on Ray against the pool of 2: {walls['--ray'] - walls['--jobs 2']:+.2f} s over {npts} points "
          f"({(walls['--ray'] - walls['--jobs 2']) / npts * 1e3:+.0f} ms a point)")
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
