"""`scc-net train codec|rate|regate`: train a sensor's codec or a rate agent, or gate a trained one again.

The flags' defaults are the configurations' own (`study.train.TrainConfig`, `rate.ppo.PPOConfig`).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from scc_net.cli.args import defaults, float_list
from scc_net.codecs.kalman_aided import MEMORY
from scc_net.codecs.learned import SIZES
from scc_net.codecs.models import DEFAULT_MODELS
from scc_net.codecs.registry import ARCHS, SKIP_SCHEMES
from scc_net.core.levels import LEVELS
from scc_net.core.scenario import load
from scc_net.rate.gate_agent import GATE_EPISODES
from scc_net.rate.ppo import PPOConfig, train_rate
from scc_net.rate.registry import INITS
from scc_net.study.train import DATA, DEFAULT_LR, DEFAULT_STEPS, TrainConfig, train_codec


def by_level(values: dict[str, float]) -> str:
    """{"L1": 1e-3, "L2": 3e-4, "L3": 3e-4} -> "L1 1e-3, L2/L3 3e-4" (levels of one value together)."""
    groups: dict[float, list[str]] = {}
    for lv, v in values.items():
        groups.setdefault(v, []).append(lv)
    return ", ".join(f"{'/'.join(lvs)} {_short(v)}" for v, lvs in groups.items())


def _short(v: float) -> str:
    return f"{v:g}" if v >= 0.01 else f"{v:.0e}".replace("e-0", "e-")


def add_train_parser(sub) -> None:
    tr = sub.add_parser("train", help="train codecs and rate agents")
    tr_sub = tr.add_subparsers(dest="train_cmd", metavar="WHAT")
    add_codec_parser(tr_sub)
    add_regate_parser(tr_sub)
    add_rate_parser(tr_sub)


def add_codec_parser(tr_sub) -> None:
    d = defaults(TrainConfig)
    tc = tr_sub.add_parser("codec", help="train one sensor's learned codec at one semantic level", description=(
        "Train sensor k's codec alone (as in the paper) at level L1 (reconstruction of y), L2 (state estimation "
        "through the differentiable Kalman filter) or L3 (LQR cost), the paper's GRU-AE / AE (--arch gru|ae) or the "
        "Kalman-aided kgru / kae, a learned correction on a classical code (sdp-dpcm for one sensor, dpcm for "
        "several) that starts equal to it bit for bit. L3 always trains on closed-loop rollouts, backpropagated "
        "through time; at L1/L2 the paper's codecs train offline on uncompressed trajectories and the Kalman-aided "
        "ones in closed loop, on the trajectories they produce themselves (--data). Bits per element are drawn "
        "from 1..6 per episode, so one codec serves every rate. A fixed noise schedule is replaced by the Markov "
        "chain between its two regimes for training. Writes <out>/<scenario>/<arch>-<level>/s<k>.pt with a JSON "
        "card, a training-curve CSV and PNG; a checkpoint (.ckpt) every --eval-every steps makes an interrupted "
        "run resume where it stopped when started again with the same arguments."))
    tc.add_argument("--scenario", default=d["scenario"], metavar="NAME|FILE", help="(default: %(default)s)")
    tc.add_argument("--sensor", type=int, default=d["sensor"], metavar="k", help="sensor index (default: %(default)s)")
    tc.add_argument("--arch", choices=tuple(ARCHS), default=d["arch"],
                    help="the paper's GRU-AE or AE, or the Kalman-aided kgru / kae (default: %(default)s)")
    tc.add_argument("--data", choices=DATA, default=d["data"],
                    help="L1/L2 training data: offline uncompressed trajectories or closed-loop rollouts with the "
                         "codec in the loop (default auto: offline for gru/ae, closed loop for kgru/kae)")
    tc.add_argument("--level", choices=LEVELS, default=d["level"], help="semantic level (default: %(default)s)")
    tc.add_argument("--size", choices=tuple(SIZES), default=d["size"],
                    help="widths: small 64/128/64 GRU 64, or the paper's 512/2048/512 GRU 512 (default: %(default)s)")
    tc.add_argument("--steps", type=int, default=d["steps"], metavar="N",
                    help=f"optimizer steps (default: {', '.join(f'{lv} {n}' for lv, n in DEFAULT_STEPS.items())})")
    tc.add_argument("--batch", type=int, default=d["batch"], metavar="B", help="episodes per step (default: %(default)s)")
    tc.add_argument("--slots", type=int, default=d["slots"], metavar="T", help="slots per training rollout (default: %(default)s)")
    tc.add_argument("--base", choices=SKIP_SCHEMES, default=d["base"],
                    help="kgru/kae: the classical code they start from (default: the best one on the level's metric, "
                         "as measured: with one sensor dpcm-alloc-l1 at L1, sdp-dpcm-l2 at L2, sdp-dpcm at L3; with "
                         "several dpcm)")
    tc.add_argument("--rates", default=d["rates"], metavar="r,r,...",
                    help="bits per element drawn for the training episodes (default: 1..6); a fraction below 1 "
                         "(closed loop only) is time-shared as `equal` shares a budget below one bit per element: "
                         "0.5 sends one bit every other slot. The held-out check always covers 1..6 and the "
                         "fractions given, so one codec still serves every rate")
    tc.add_argument("--burn-in", type=int, default=d["burn_in"], metavar="N",
                    help="the rollout window starts after at most N slots of the episode, run without gradient "
                         "(default: anywhere in the episode for gru/ae, 50 for kgru/kae)")
    tc.add_argument("--share", type=int, default=d["share"], metavar="G",
                    help="closed loop: groups of G episodes of a batch share their channel states, link losses and "
                         "r (their plant and sensor noise stay their own), so the skip path's covariance work runs "
                         "once per group: about 1.7x the episode-slots per second at --batch 1024 --share 8 "
                         "(bench/train.py), with fewer distinct channel histories per step (default: %(default)s)")
    tc.add_argument("--lr", type=float, default=d["lr"], help=f"Adam learning rate (default: {by_level(DEFAULT_LR)})")
    tc.add_argument("--memory", choices=MEMORY, default=d["memory"],
                    help="kgru: its GRU beside the kae's network, adding a memory term that starts at zero, or in "
                         "its path, the head reading the GRU's state alone (default: beside for a kgru started "
                         "from a kae, else path, as the shipped kgru-l3 and paper-multi codecs)")
    tc.add_argument("--gate-episodes", type=int, default=d["gate_episodes"], metavar="E",
                    help="kgru/kae: paired episodes per rate of the gate that switches the corrections on where "
                         "they beat the skip path by 2 standard errors, of a seed of its own (default: %(default)s)")
    tc.add_argument("--eval-every", type=int, default=d["eval_every"], metavar="N", help="held-out evaluation + checkpoint period")
    tc.add_argument("--heldout", type=int, default=d["heldout"], metavar="E",
                    help="held-out full-length episodes, r = 1..6 in turn, that pick the shipped weights and fill the "
                         "card's heldout_eval (default: %(default)s)")
    tc.add_argument("--init", default=d["init"], metavar="auto|none|kae|PATH",
                    help="initial weights: auto = for gru/ae the level below's checkpoint of the same arch in --out "
                         "if there is one (L2 from L1, L3 from L2), for kgru/kae the skip path alone; none = random "
                         "(kgru/kae: the skip path); kae = for kgru the trained kae of the same level in --out; "
                         "PATH a checkpoint of the same arch, or for kgru a trained kae: the kgru then equals that "
                         "kae bit for bit at step 0 (default: %(default)s)")
    tc.add_argument("--seed", type=int, default=d["seed"], help="training seed (default: %(default)s)")
    tc.add_argument("--out", type=Path, default=None, metavar="DIR", help="models folder (default: the shipped models/)")
    tc.add_argument("--no-progress", action="store_true")


def add_regate_parser(tr_sub) -> None:
    rg = tr_sub.add_parser("regate", help="re-run the gate of a Kalman-aided codec or a cloned rate agent, "
                           "without retraining", description=(
        "Re-run the gate of trained checkpoints with the current rule, without retraining: the weights stay. "
        "A kgru / kae codec (s<k>.pt): its corrections go on at a rate only for a paired held-out gain above 2 "
        "standard errors, on the gate's own episodes its card names (not the episodes that picked its weights); "
        "its card's gate and heldout_eval are replaced. "
        "A rate agent cloned from a teacher (agent.pt): its grants are deployed at a "
        f"budget only for a paired gain over the teacher above 2 standard errors, on {GATE_EPISODES} episodes per budget of "
        "the gate's own seed; at every other budget the teacher runs. Each card keeps the old gate and this "
        "command under `regated`. Examples: scc-net train regate scc_net/models/paper-single/kgru-l3/s0.pt; "
        "scc-net train regate scc_net/models/paper-multi/ppo-l3/agent.pt"))
    rg.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                    help="checkpoints (<models>/<scenario>/<scheme>/s<k>.pt or <models>/<scenario>/<agent>/agent.pt)")


def add_rate_parser(tr_sub) -> None:
    d = PPOConfig()
    p = tr_sub.add_parser("rate", help="train a PPO rate agent for one semantic level", description=(
        "Train the recurrent PPO rate agent of one level on the batched rate-allocation environment "
        "(scc_net.rate.envs): reward -(L_l + beta V_t sum_s R_t^s), beta 0.05/0.01/0.03 for L1/L2/L3. One agent "
        "serves every budget: each training episode draws R from --budget. With --init greedy (the default) "
        "or equal the agent also sees that classical allocator's proposal and is first trained to copy it "
        "(behaviour cloning, critic included), so PPO starts where the allocator is. Prints a progress bar, evaluates on held-out "
        "episodes at every budget every --eval-every episodes (the clone too), ships the weights with the best "
        "held-out score, and writes <out>/<scenario>/ppo-<level>[-<codecs>]/agent.pt (and clone.pt) with a JSON "
        "card and a training-curve CSV and PNG; a checkpoint (agent.ckpt) at every evaluation makes an "
        "interrupted run resume where it stopped when started again with the same arguments."))
    p.add_argument("--scenario", default=d.scenario, metavar="NAME|FILE", help="(default: %(default)s)")
    p.add_argument("--level", choices=LEVELS, default=d.level, help="semantic level (default: %(default)s)")
    p.add_argument("--budget", default=",".join(f"{b:g}" for b in d.budgets), metavar="R[,R...]",
                   help="budget(s) in bits per slot over all sensors, drawn per episode (default: %(default)s)")
    p.add_argument("--codecs", default=d.codecs, metavar="level|SCHEME",
                   help="frozen codecs: `level` = the level's Kalman-aided GRU-AE (kgru-l*) from models/, the "
                        "paper's pairing with codecs that hold the loop, or a scheme such as dpcm (default: "
                        "%(default)s; the agent is then named ppo-<level>, else ppo-<level>-<scheme>)")
    p.add_argument("--init", choices=INITS, default=d.init,
                   help="greedy: clone the level's greedy allocator before PPO; equal: clone equal allocation (the "
                        "best classical answer for L1); none: the paper's random start (name gets -scratch) "
                        "(default: %(default)s)")
    p.add_argument("--bc-episodes", type=int, default=d.bc_episodes, metavar="N",
                   help="cloning episodes of every environment (default: %(default)s)")
    p.add_argument("--bc-lr", type=float, default=d.bc_lr, help="cloning's learning rate (default: %(default)s)")
    p.add_argument("--lr", type=float, default=d.lr, help="PPO's learning rate (default: %(default)s)")
    p.add_argument("--ent-coef", type=float, default=d.ent_coef, help="entropy bonus (default: %(default)s)")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, metavar="N",
                   help="held-out episodes per budget at each evaluation (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.episodes * d.num_envs * load(d.scenario).slots, metavar="N",
                   help="environment slots in all, rounded up to whole episodes of every environment "
                        "(default: %(default)s)")
    p.add_argument("--envs", type=int, default=d.num_envs, help="parallel environments (default: %(default)s)")
    p.add_argument("--eval-every", type=int, default=d.eval_every, metavar="N",
                   help="held-out evaluation + checkpoint period, in episodes (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="training seed (default: %(default)s)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="models folder (default: the shipped models/)")
    p.add_argument("--no-progress", action="store_true")


def cmd_train(args: argparse.Namespace, argv: list[str]) -> int:
    if args.train_cmd == "rate":
        return cmd_train_rate(args, argv)
    if args.train_cmd == "regate":
        return cmd_regate(args)
    if args.train_cmd != "codec":
        raise ValueError("train: expected `scc-net train codec|regate|rate ...` (see --help)")
    return cmd_train_codec(args, argv)


def cmd_train_codec(args: argparse.Namespace, argv: list[str]) -> int:
    if args.size == "small":
        torch.set_num_threads(1)  # small nets: threads cost more than they give
    cfg = TrainConfig(scenario=args.scenario, sensor=args.sensor, arch=args.arch, level=args.level, size=args.size,
                      steps=args.steps, seed=args.seed, batch=args.batch, slots=args.slots, lr=args.lr,
                      eval_every=args.eval_every, heldout=args.heldout, init=args.init, data=args.data,
                      burn_in=args.burn_in, base=args.base, share=args.share, gate_episodes=args.gate_episodes,
                      memory=args.memory,
                      rates=None if args.rates is None else float_list(args.rates, "--rates"))
    card = train_codec(cfg, args.out or DEFAULT_MODELS, progress=not args.no_progress, argv=argv)
    print(json.dumps({k: card[k] for k in ("scheme", "scenario", "sensor", "steps", "wall_time_s", "parameters",
                                           "final_heldout_loss")}))
    return 0


def cmd_regate(args: argparse.Namespace) -> int:
    from scc_net.rate.gate_agent import regate as regate_agent
    from scc_net.study.gate_codec import regate as regate_codec

    torch.set_num_threads(1)  # small nets: threads cost more than they give
    for path in args.paths:
        argv = ["train", "regate", str(path)]
        if path.name == "agent.pt":
            card = regate_agent(path, argv=argv)
            print(json.dumps({"path": str(path), "on": [b for b, g in card["gate"]["budgets"].items() if g["on"]]}),
                  flush=True)
            continue
        card = regate_codec(path, argv=argv)
        before = card["regated"]["gate_before"]
        print(json.dumps({"path": str(path), "on": [int(r) for r, g in card["gate"].items() if g["on"]],
                          "before": [int(r) for r, g in before.items() if g["on"]]}), flush=True)
    return 0


def cmd_train_rate(args: argparse.Namespace, argv: list[str]) -> int:
    budgets = float_list(str(args.budget), "--budget")
    min_envs = PPOConfig.num_minibatches
    if args.steps < 1 or args.envs < min_envs:
        raise ValueError(f"--steps and --envs: expected positive integers (--envs >= {min_envs})")
    if args.bc_episodes < 1 or args.eval_episodes < 1 or not (args.lr > 0 and args.bc_lr > 0) or not args.ent_coef >= 0:
        raise ValueError("--bc-episodes, --eval-episodes: expected positive integers; --lr, --bc-lr > 0; "
                         "--ent-coef >= 0")
    torch.set_num_threads(1)  # small nets, many small ops: threads cost more than they give
    scn = load(args.scenario)
    per_episode = args.envs * scn.slots
    cfg = PPOConfig(scenario=args.scenario, level=args.level, codecs=args.codecs, budgets=budgets,
                    episodes=-(-args.steps // per_episode), seed=args.seed, num_envs=args.envs,
                    eval_every=args.eval_every, init=args.init, bc_episodes=args.bc_episodes, bc_lr=args.bc_lr, lr=args.lr,
                    ent_coef=args.ent_coef, eval_episodes=args.eval_episodes)
    card = train_rate(cfg, args.out or DEFAULT_MODELS, progress=not args.no_progress, argv=argv)
    print(json.dumps({k: card[k] for k in ("policy", "scenario", "codecs", "env_slots", "wall_time_s",
                                           "parameters", "selected_episode", "selected_heldout")}))
    return 0
