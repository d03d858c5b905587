"""The training commands behind every checkpoint in models/, and a runner that replays them.

`scc-net reproduce compression --retrain` and `scc-net reproduce rate --retrain` run exactly these,
so a shipped model's card and this list say the same thing. A chain runs in order within one task (L2
starts from L1's weights, L3 from L2's); independent chains are the tasks of one executor (`--jobs N` or
`--ray`, as the studies' points), each pinned to one thread. On Ray the output folder must be one that every
node sees at the same path (docs/sweeps.md). A step whose card already holds exactly its command is not
run again, so a stopped retraining continues where it was.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from scc_net.core.interrupt import die_with_parent
from scc_net.study.executor import Executor, LocalPool, Needs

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


# Kalman-aided codecs: closed-loop training at every level, each from its skip path, except that on paper-single
# a kgru at L1 and L2 starts from the trained kae of its level (`--init kae`: that kae bit for bit, plus a memory
# term at zero), so it ships at least what the kae found.
KA_MULTI_STEPS = 100
KA_BATCH = 128


def kalman_aided(scenario: str, sensor: int, arch: str, level: str) -> list[str]:
    cmd = ["train", "codec", "--scenario", scenario, "--sensor", str(sensor), "--arch", arch, "--level", level]
    if scenario == "cartpole-one-sensor":
        # The pole is lost below 4 bits a slot by the skip path (sdp-dpcm), so lost episodes, not gradients, are
        # all there is at 1..3: train where it holds, and let the gate judge every rate.
        return cmd + ["--steps", "200", "--batch", str(KA_BATCH), "--lr", "3e-4", "--rates", "4,5",
                      "--eval-every", "25", "--seed", "1"]
    if scenario == "paper-single" and level == "L3":
        # sdp-dpcm is within 0.5 % of uncompressed from 6 bits per slot on: the room is at r = 1..2, so
        # train there, gently, and let the per-rate gate keep the skip path elsewhere.
        return cmd + ["--steps", "200", "--batch", str(KA_BATCH), "--lr", "3e-4", "--rates", "1,2",
                      "--eval-every", "25", "--seed", "1"]
    if scenario == "paper-single":
        # L1 at every rate, L2 at r = 1..2 where its gains are (at lr 1e-3 over 1..6 they were half as large); the
        # kgru continues its kae gently (at 3e-4 its held-out loss only rose from the kae's).
        steps = 200 if (arch, level) == ("kae", "L2") else 100
        return cmd + ["--steps", str(steps), "--batch", str(KA_BATCH), "--lr", "3e-4" if arch == "kae" else "1e-4"] + (
            ["--rates", "1,2"] if level == "L2" else []) + (["--init", "kae"] if arch == "kgru" else []) + [
            "--eval-every", "25", "--seed", "1"]
    # paper-multi L1 trains where `equal` puts its sensors at the lowest budgets: half a bit per element (one bit
    # every other slot, R = 2) and one bit (R = 4); over 1..6 it had found nothing at r = 1 alone.
    rates = ["--rates", "0.5,1"] if level == "L1" else []
    return cmd + ["--steps", str(KA_MULTI_STEPS), "--batch", str(KA_BATCH), "--lr", "1e-3", *rates, "--eval-every",
                  "25", "--seed", "1"]


def chains(which: str = "all") -> list[list[list[str]]]:
    """Independent chains of `scc-net` argument lists: paper-single (GRU, AE; kae then kgru at L1 and L2, and
    either at L3), paper-multi (GRU, kgru; 4 sensors), the scenes beyond the paper (kgru-l3 on the one-sensor
    cart-pole). `which`: all, paper (the paper's two scenes), paper-single, paper-multi, scenes, or kalman-aided (only
    the kgru/kae ones)."""
    single = [chain("paper-single", 0, a, SINGLE_STEPS) for a in ("gru", "ae")]
    multi = [chain("paper-multi", s, "gru", MULTI_STEPS) for s in range(4)]
    ka_single = [[kalman_aided("paper-single", 0, a, lv) for a in ("kae", "kgru")] for lv in ("L1", "L2")]
    ka_single += [[kalman_aided("paper-single", 0, a, "L3")] for a in ("kgru", "kae")]
    ka_multi = [[kalman_aided("paper-multi", s, "kgru", lv)] for s in range(4) for lv in ("L1", "L2", "L3")]
    scenes = [[kalman_aided("cartpole-one-sensor", 0, "kgru", "L3")]]
    paper = single + multi + ka_single + ka_multi
    return {"all": paper + scenes, "paper": paper, "paper-single": single + ka_single,
            "paper-multi": multi + ka_multi, "scenes": scenes, "kalman-aided": ka_multi + ka_single + scenes}[which]


# A training task: one thread (torch and BLAS), a CPU, and the memory of a training process beside its worker.
TRAINING = Needs(cpus=1, memory_mb=2048, threads=1)


def _run_logged(cmd: list[str], out: Path, log_path: Path) -> None:
    """`scc-net <cmd> --out <out> --no-progress` in a subprocess, its output in `log_path`."""
    with open(log_path, "w") as log:
        full = [sys.executable, "-m", "scc_net", *cmd, "--out", str(out), "--no-progress"]
        print(" ".join(full[2:]), file=sys.stderr, flush=True)
        # Tied to its task's worker: a worker stopped (Ctrl-C, a failed task) or killed takes its training along.
        subprocess.run(full, stdout=log, stderr=subprocess.STDOUT, check=True, preexec_fn=die_with_parent)


def _trained(card: Path, cmd: list[str]) -> bool:
    """The card exists and was written by exactly this command."""
    return card.is_file() and json.loads(card.read_text())["command"].startswith("scc-net " + " ".join(cmd) + " ")


def _codec_id(cmd: list[str]) -> tuple[str, str, str, str]:
    """(scenario, sensor, arch, level) of a `chain` command (its fixed argument order)."""
    scn, k, arch, level = cmd[3:10:2]
    return scn, k, arch, level


def train_chain(chain_: list[list[str]], out: str, log_dir: str) -> list[dict]:
    """One task: the chain's commands in order (each skipped when its card holds exactly its command); the cards."""
    cards = []
    for cmd in chain_:
        scn, k, arch, level = _codec_id(cmd)
        card = Path(out) / scn / f"{arch}-{level.lower()}" / f"s{k}.json"
        if not _trained(card, cmd):
            _run_logged(cmd, Path(out), Path(log_dir) / f"{scn}-{k}-{arch}-{level}.log")
        cards.append(json.loads(card.read_text()))
    return cards


def _label(chain_: list[list[str]]) -> str:
    scn, k, arch, _ = _codec_id(chain_[0])
    return f"{scn}/s{k}/{arch}/" + "+".join(_codec_id(c)[3] for c in chain_)


def _run_tasks(fn, items: list, labels: list[str], out: Path, log_dir: Path, executor: Executor | int,
               desc: str, progress: bool) -> float:
    ex = executor if isinstance(executor, Executor) else LocalPool(int(executor))
    got: dict[int, object] = {}
    t0 = time.perf_counter()
    ex.run(fn, items, {"out": str(out), "log_dir": str(log_dir)}, TRAINING, labels=labels, desc=desc,
           progress=progress, log=log_dir / "sweep.log", on_result=got.__setitem__)
    if len(got) != len(items):
        raise RuntimeError(f"{desc}: {len(items) - len(got)} of {len(items)} tasks gave no result")
    return time.perf_counter() - t0


def run_chains(out: Path, which: str = "all", executor: Executor | int = 2, log_dir: Path | None = None,
               progress: bool = True) -> float:
    """Run the chains as tasks of `executor` (or that many local processes), writing into `out`; returns the
    wall time in seconds."""
    log_dir = log_dir or out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    todo = chains(which)
    return _run_tasks(train_chain, todo, [_label(c) for c in todo], out, log_dir, executor, "retrain codecs", progress)


# The rate agents: each level cloned from its best classical allocator (equal for L1's reconstruction
# error, greedy for L2 and L3), then fine-tuned by PPO.
RATE_TEACHER = {"L1": "equal", "L2": "greedy", "L3": "greedy"}
RATE_ENV_SLOTS = 64000  # PPO fine-tuning: 4 episodes of 32 environments x 500 slots, after 4 of cloning
RATE_TUNING = ["--bc-episodes", "4", "--lr", "3e-5", "--ent-coef", "0", "--eval-episodes", "8", "--eval-every", "2"]
# Over each level's kgru codecs and dpcm at every level; and over each level's own dpcm-alloc, the code whose
# bits serve that level's error (dpcm-alloc-l1 / -l2 / dpcm-alloc).
RATE_CODECS = (("level", ("L1", "L2", "L3")), ("dpcm", ("L1", "L2", "L3")), ("dpcm-alloc", ("L3",)),
               ("dpcm-alloc-l2", ("L2",)), ("dpcm-alloc-l1", ("L1",)))
# The paper's recipe (random init, 480 000 slots), shipped as ppo-scratch-l*-dpcm for the record.
SCRATCH_ENV_SLOTS = 480000


def rate_commands(scratch: bool = False) -> list[list[str]]:
    """The shipped PPO rate agents of paper-multi (budget-conditioned); `scratch`: the paper's-recipe ones too."""
    base = ["train", "rate", "--scenario", "paper-multi", "--level"]
    cmds = [base + [lv, "--codecs", codecs, "--init", RATE_TEACHER[lv], "--steps", str(RATE_ENV_SLOTS), *RATE_TUNING,
                    "--seed", "1"] for codecs, levels in RATE_CODECS for lv in levels]
    if scratch:
        cmds += [base + [lv, "--codecs", "dpcm", "--init", "none", "--steps", str(SCRATCH_ENV_SLOTS), "--seed", "1"]
                 for lv in ("L1", "L2", "L3")]
    return cmds


def run_rate(out: Path, executor: Executor | int = 2, log_dir: Path | None = None, scratch: bool = False,
             progress: bool = True) -> float:
    """Train the rate agents into `out` as tasks of `executor` (skipping any whose card has the same command);
    wall time in s."""
    from scc_net.codecs.models import DEFAULT_MODELS

    log_dir = log_dir or out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    # The agents train over the shipped codecs; evaluating <out> needs them there too.
    for codec in (DEFAULT_MODELS / "paper-multi").iterdir():
        link = out / "paper-multi" / codec.name
        if codec.is_dir() and not codec.name.startswith("ppo-") and not link.exists():
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(codec.resolve(), target_is_directory=True)

    cmds = rate_commands(scratch)
    return _run_tasks(train_agent, cmds, [_agent(c) for c in cmds], out, log_dir, executor, "retrain agents",
                      progress)


def _agent(cmd: list[str]) -> str:
    from scc_net.rate.registry import agent_name

    return agent_name(cmd[5], cmd[cmd.index("--codecs") + 1], cmd[cmd.index("--init") + 1])


def train_agent(cmd: list[str], out: str, log_dir: str) -> dict:
    """One task: a rate agent's training (skipped when its card holds exactly its command); its card."""
    name = _agent(cmd)
    card = Path(out) / "paper-multi" / name / "agent.json"
    if not _trained(card, cmd):
        _run_logged(cmd, Path(out), Path(log_dir) / f"paper-multi-{name}.log")
    return json.loads(card.read_text())
