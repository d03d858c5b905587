"""The training commands behind every checkpoint in models/, and a runner that replays them.

`scc-net reproduce compression --retrain` (and `scc-net train shipped`) run exactly these,
so a shipped model's card and this list say the same thing. Chains run in order within a
job (L2 starts from L1's weights, L3 from L2's); independent chains run in parallel.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

SINGLE_STEPS = {"L1": 300, "L2": 200, "L3": 300}
MULTI_STEPS = {"L1": 150, "L2": 100, "L3": 200}
L3_BATCH = 32  # online rollouts cost more per episode than the offline levels


def chain(scenario: str, sensor: int, arch: str, steps: dict[str, int]) -> list[list[str]]:
    cmds = []
    for level in ("L1", "L2", "L3"):
        cmd = ["train", "codec", "--scenario", scenario, "--sensor", str(sensor), "--arch", arch,
               "--level", level, "--steps", str(steps[level]), "--seed", "1"]
        if level == "L3":
            cmd += ["--batch", str(L3_BATCH)]
        cmds.append(cmd)
    return cmds


# Kalman-aided codecs: each level starts from its skip path (no chain), closed-loop training at every level.
KA_STEPS = {"paper-single": 150, "paper-multi": 100}
KA_BATCH = 128


def kalman_aided(scenario: str, sensor: int, arch: str, level: str) -> list[str]:
    cmd = ["train", "codec", "--scenario", scenario, "--sensor", str(sensor), "--arch", arch, "--level", level]
    if scenario == "paper-single" and level == "L3":
        # sdp-dpcm is within 0.5 % of uncompressed from 6 bits per slot on: the room is at r = 1..2, so
        # train there, gently, and let the per-rate gate keep the skip path elsewhere.
        return cmd + ["--steps", "200", "--batch", str(KA_BATCH), "--lr", "3e-4", "--rates", "1,2",
                      "--eval-every", "25", "--seed", "1"]
    return cmd + ["--steps", str(KA_STEPS[scenario]), "--batch", str(KA_BATCH), "--lr", "1e-3", "--eval-every", "25",
                  "--seed", "1"]


def chains(which: str = "all") -> list[list[list[str]]]:
    """Independent chains of `scc-net` argument lists: paper-single (GRU, AE; kgru, kae), paper-multi (GRU, kgru;
    4 sensors). `which`: all, paper-single, paper-multi, or kalman-aided (only the kgru/kae ones)."""
    single = [chain("paper-single", 0, a, SINGLE_STEPS) for a in ("gru", "ae")]
    multi = [chain("paper-multi", s, "gru", MULTI_STEPS) for s in range(4)]
    ka_single = [[kalman_aided("paper-single", 0, a, lv)] for a in ("kgru", "kae") for lv in ("L1", "L2", "L3")]
    ka_multi = [[kalman_aided("paper-multi", s, "kgru", lv)] for s in range(4) for lv in ("L1", "L2", "L3")]
    return {"all": single + multi + ka_single + ka_multi, "paper-single": single + ka_single,
            "paper-multi": multi + ka_multi, "kalman-aided": ka_multi + ka_single}[which]


def _run_logged(cmd: list[str], out: Path, log_path: Path) -> None:
    """`scc-net <cmd> --out <out> --no-progress` in a subprocess, its output in `log_path`."""
    with open(log_path, "w") as log:
        full = [sys.executable, "-m", "scc_net", *cmd, "--out", str(out), "--no-progress"]
        print(" ".join(full[2:]), file=sys.stderr, flush=True)
        subprocess.run(full, stdout=log, stderr=subprocess.STDOUT, check=True)


def run_chains(out: Path, which: str = "all", jobs: int = 2, log_dir: Path | None = None) -> float:
    """Run the chains with `jobs` workers, writing into `out`; returns the wall time in seconds."""
    log_dir = log_dir or out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)

    def run(ch: list[list[str]]) -> None:
        for cmd in ch:
            scn, k, arch, level = cmd[3:10:2]
            card = out / scn / f"{arch}-{level.lower()}" / f"s{k}.json"
            if card.is_file() and json.loads(card.read_text())["command"].startswith("scc-net " + " ".join(cmd) + " "):
                continue  # already trained with exactly this command
            _run_logged(cmd, out, log_dir / f"{scn}-{k}-{arch}-{level}.log")

    t0 = time.perf_counter()
    with ThreadPoolExecutor(jobs) as ex:
        list(ex.map(run, chains(which)))
    return time.perf_counter() - t0


RATE_ENV_SLOTS = 480000  # 30 episodes of 32 environments x 500 slots


def rate_commands() -> list[list[str]]:
    """The shipped PPO rate agents of paper-multi, one per level (dpcm codecs, budget-conditioned)."""
    return [["train", "rate", "--scenario", "paper-multi", "--level", lv, "--codecs", "dpcm",
             "--steps", str(RATE_ENV_SLOTS), "--seed", "1"] for lv in ("L1", "L2", "L3")]


def run_rate(out: Path, jobs: int = 2, log_dir: Path | None = None) -> float:
    """Train the rate agents into `out` (skipping any whose card has the same command); wall time in s."""
    log_dir = log_dir or out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)

    def run(cmd: list[str]) -> None:
        card = out / "paper-multi" / f"ppo-{cmd[5].lower()}" / "agent.json"
        if card.is_file() and json.loads(card.read_text())["command"].startswith("scc-net " + " ".join(cmd) + " "):
            return
        _run_logged(cmd, out, log_dir / f"paper-multi-ppo-{cmd[5]}.log")

    t0 = time.perf_counter()
    with ThreadPoolExecutor(jobs) as ex:
        list(ex.map(run, rate_commands()))
    return time.perf_counter() - t0
