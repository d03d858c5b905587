"""A service stalled in a realtime run, against the same run without the stall: `python bench/stall.py`.

Runs `scc-net run --mode realtime` (paper-multi, dpcm, budget 8, 200 slots of 100 ms, seed 0) once as it
is and once with one service stopped (SIGSTOP) at slot 40 for 4 s and then continued (SIGCONT), and prints
for each: the run's exit code, its LQR cost, the mean stage cost and squared estimation error over slots
120..199 (the loop after it has had 8 s to recover), the stall the run reported, the counters that say what
was missed, and whether the recording verifies and `info`'s metrics equal the run's.

    python bench/stall.py --service fusion          # or link, sensor-0, controller, plant
    python bench/stall.py --service all             # each of them in turn
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from scc_net.record import recording
from scc_net.record import replay  # noqa: E402

SERVICES = ("fusion", "link", "sensor-0", "controller", "plant")
TAIL = slice(120, 200)


def truth_slots(path: Path) -> dict[int, float]:
    """slot -> stage cost, from the recording as far as it has been written."""
    try:
        return {r.body["slot"]: r.body["cost"] for r in recording.Stream(path) if r.topic == "plant/truth"}
    except (ValueError, OSError):
        return {}


def launch(out: Path, stall: str | None, at: int = 40, seconds: float = 4.0, budget: float = 8.0,
           seed: int = 0) -> tuple[subprocess.CompletedProcess, int | None]:
    """`scc-net run` (realtime, 200 slots) with service `stall` stopped at slot `at` for `seconds`: the
    finished process (stdout: the run's JSON) and the slot the plant was at when the stop began."""
    cmd = [sys.executable, "-m", "scc_net", "run", "--scenario", "paper-multi", "--scheme", "dpcm", "--budget",
           str(budget), "--slots", "200", "--seed", str(seed), "--mode", "realtime", "--out", str(out),
           "--json", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stalled_at = None
    try:
        if stall:
            pid = None
            while pid is None and proc.poll() is None:
                for log in out.glob(f"*/logs/{stall}.log"):
                    if m := re.search(r"ready \(pid (\d+)\)", log.read_text()):
                        pid = int(m.group(1))
                time.sleep(0.05)
            while proc.poll() is None and not any(t >= at for t in truth_slots(next(out.glob("*/run.mcap")))):
                time.sleep(0.05)
            os.kill(pid, signal.SIGSTOP)
            stalled_at = max(truth_slots(next(out.glob("*/run.mcap"))), default=-1)
            time.sleep(seconds)
            os.kill(pid, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr), stalled_at


def slot_series(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per slot: the stage cost, and the squared estimation error |x - x̂|² (NaN where no estimate)."""
    x, x_hat, cost = {}, {}, {}
    for r in recording.Stream(path):
        if r.topic == "plant/truth":
            x[r.body["slot"]], cost[r.body["slot"]] = np.array(r.body["x"]), r.body["cost"]
        elif r.topic == "fusion/estimate":
            x_hat.setdefault(r.body["slot"], np.array(r.body["x_hat"]))
    T = max(cost) + 1
    err = [float(np.sum((x[t] - x_hat[t]) ** 2)) if t in x and t in x_hat else np.nan for t in range(T)]
    return np.array([cost.get(t, np.nan) for t in range(T)]), np.array(err)


def run(out: Path, args: argparse.Namespace, stall: str | None) -> dict:
    done, stalled_at = launch(out, stall, args.at, args.seconds, args.budget, args.seed)
    res = {"rc": done.returncode, "stalled_at_slot": stalled_at}
    if done.returncode != 0:
        res["error"] = done.stderr.strip().splitlines()[-1:]
        return res
    m = json.loads(done.stdout)
    path = Path(m["recording"])
    cost, err = slot_series(path)
    ver = replay.verify(recording.Stream(path))
    info = replay.info(recording.Stream(path))
    res.update(lqr_cost=m["lqr_cost"], tail_cost=float(np.nanmean(cost[TAIL])), tail_est_err=float(np.nanmean(err[TAIL])),
               stalls=m.get("stalls"), estimates_late=m.get("estimates_late"),
               controller_missed=m.get("controller_missed"), control_misses=m.get("control_misses"),
               shim=[{k: v for k, v in s.items() if v and k != "header_bytes"} for s in m["shim"]],
               verify_ok=ver["ok"], verify_first=ver["first_mismatches"][:2],
               info_equals_run=all(info["metrics"].get(k) == m[k] for k in ("lqr_cost", "bits_per_slot",
                                                                             "codewords_sha256"))
               and info["shim"] == m["shim"])
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--service", default="fusion", choices=(*SERVICES, "all"))
    ap.add_argument("--at", type=int, default=40, help="slot at which the service is stopped")
    ap.add_argument("--seconds", type=float, default=4.0, help="how long it stays stopped")
    ap.add_argument("--budget", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep the runs' folders here")
    ap.add_argument("--no-baseline", action="store_true", help="only the stalled runs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = args.keep or tmp
        if not args.no_baseline:
            base = run(Path(tmp) / "base", args, None)
            print(json.dumps({"stall": None, **base}))
        for name in SERVICES if args.service == "all" else (args.service,):
            print(json.dumps({"stall": name, **run(Path(tmp) / name, args, name)}), flush=True)


if __name__ == "__main__":
    main()
