"""`scc-net`: the command line.

    scc-net run       multi-process emulation over Zenoh (lockstep or realtime), same metrics + shim counters
    scc-net sim       in-process batched simulation, prints metrics (JSON with --json)
    scc-net replay    republish a recording onto Zenoh, or --verify it offline
    scc-net info      summarize a recording
    scc-net plot      PNG figures of a recorded run (trajectories, bits, cost)
    scc-net view      a recording in the Rerun viewer (native, or --web on 127.0.0.1)
    scc-net bound     steady-state lower bound of each level's error at R bits per slot (SDP, water-filling)
    scc-net scenario  list presets, or print one as TOML that --scenario accepts back
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import torch

from scc_net import __version__
from scc_net.rate.policies import POLICIES
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import MAX_SLOTS, PRESETS, ScenarioError, dumps, load
from scc_net.rate.assemble import build
from scc_net.codecs.models import SKIP_SCHEMES
from scc_net.codecs.schemes import SCHEMES
from scc_net.core.sim import Rollout, metrics, rollout


def _add_run_args(p: argparse.ArgumentParser) -> None:
    """Arguments shared by `sim` and (later) `run`."""
    p.add_argument("--scenario", default="paper-multi", metavar="NAME|FILE",
                   help=f"preset ({', '.join(PRESETS)}) or a TOML file (default: %(default)s)")
    p.add_argument("--scheme", default=None, metavar="S",
                   help=f"codec scheme: {', '.join(SCHEMES)}, or your own codec class as package.module:ClassName "
                        "(default: dpcm, or with --policy ppo-l* the codecs its agent was trained with)")
    p.add_argument("--models", type=Path, default=None, metavar="DIR",
                   help="trained checkpoints for the learned schemes (default: the shipped models/)")
    p.add_argument("--policy", default=None, metavar="P",
                   help=f"rate policy: {', '.join(POLICIES)} (drift-plus-penalty on a Kalman model), a trained "
                        "agent in --models (ppo-l1..3 over their level's kgru codecs, ppo-l1..3-dpcm over dpcm, "
                        "ppo-l1-dpcm-alloc-l1, ppo-l2-dpcm-alloc-l2 and ppo-l3-dpcm-alloc over their level's "
                        "dpcm-alloc, "
                        "bc-… the same runs' clones of their classical teacher before PPO, ppo-scratch-l1..3-dpcm "
                        "the paper's recipe), or your own RatePolicy class as "
                        "package.module:ClassName (default: fixed with --rate, equal with --budget)")
    p.add_argument("--rate", type=int, default=None, metavar="r",
                   help="bits per latent element for every sensor, 0..6 (policy fixed; default 2)")
    p.add_argument("--budget", type=float, default=None, metavar="R",
                   help="long-term budget in bits per slot over all sensors (policy equal)")
    p.add_argument("--slots", type=int, default=None, metavar="N", help="slots per episode (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0, help="run seed; every random stream derives from it (default: 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="scc-net", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"scc-net {__version__}")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")

    sim = sub.add_parser("sim", help="batched in-process simulation", description=(
        "Simulate E episodes of the closed loop in one batched torch rollout and print "
        "lqr_cost (true tracking cost of the controlled vehicle per slot), est_mse, rec_mse, bits and "
        "the SHA-256 of every codeword. Same seed, same codewords, same trajectory."))
    _add_run_args(sim)
    sim.add_argument("--episodes", type=int, default=20, metavar="E", help="episodes (default: %(default)s)")
    sim.add_argument("--batch", type=int, default=256, metavar="B", help="episodes stepped together (default: %(default)s)")
    sim.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    sim.add_argument("--no-paired", action="store_true",
                     help="skip the uncompressed run on the same noise behind lqr_cost_excess (cost minus uc's)")

    run = sub.add_parser("run", help="multi-process emulation over Zenoh", description=(
        "Spawn the plant, one process per sensor, the link shim, fusion, controller and rate agent as separate "
        "processes talking over Zenoh, run one episode and print the same metrics as `scc-net sim --episodes 1` "
        "plus the link shim's per-sensor counters under `shim`. The transport is a star: the launcher is the "
        "run's Zenoh router (with --zenohd, your zenohd is) and each service an authenticated client of it on "
        "explicit endpoints, loopback by default (--listen, --connect), with multicast scouting off."))
    _add_run_args(run)
    run.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                     help="lockstep: each slot completes before the next (deterministic, fast); "
                          "realtime: a slot every dt x time-scale seconds (default: %(default)s)")
    run.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                     help="realtime slot period = dt x X seconds (default: %(default)s)")
    run.add_argument("--deadline", type=float, default=0.5, metavar="F",
                     help="realtime: a codeword must reach the link within F x period of its slot start (default: %(default)s)")
    run.add_argument("--out", type=Path, default=Path("recordings"), help="run folder root (default: %(default)s)")
    run.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                     help="launcher's Zenoh endpoint (default tcp/127.0.0.1:<free port>)")
    run.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                     help="endpoint the services connect to (default: the launcher's)")
    run.add_argument("--zenohd", type=Path, default=None, metavar="FILE",
                     help="write the run's router configuration to FILE (and its passwords to FILE.users, both "
                          "mode 0600) for you to start `zenohd -c FILE` on the --connect endpoint; the launcher "
                          "then joins that router like the services, instead of being the router itself")
    run.add_argument("--external", action="append", default=[], metavar="SERVICE",
                     help="do not start this service (e.g. sensor-0), wait for it: its command line, with its "
                          "credentials file, is printed on stderr for you to start it, e.g. on another host "
                          "(repeatable)")
    run.add_argument("--fault", action="append", default=[], metavar="S=KIND",
                     help="inject a sensor fault: garbage, over-budget, slow:SECONDS (every codeword that late) or "
                          "late:P (realtime: each codeword past its deadline with probability P) (repeatable)")
    run.add_argument("--over-budget", choices=("drop", "truncate"), default="drop",
                     help="link shim's action on over-budget codewords (truncate: prefix-decodable codecs only)")
    run.add_argument("--record", type=Path, default=None, metavar="PATH",
                     help="MCAP file for every message and state (default: <out>/<run-id>/run.mcap)")
    run.add_argument("--no-record", action="store_true", help="run without the recorder")
    run.add_argument("--rerun", nargs="?", const="spawn", choices=("spawn", "web"), default=None,
                     help="stream the run to Rerun: a native viewer (default) or the web viewer on 127.0.0.1, "
                          "served after the run until Ctrl-C or SIGTERM (--port, --grpc-port, --open)")
    from scc_net.record.viewer import add_port_args
    add_port_args(run)
    run.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")

    rp = sub.add_parser("replay", help="republish a recording onto Zenoh, or --verify it offline", description=(
        "Publish a recording's messages back onto Zenoh under scc/<run-id>/ with the recorded timing, acting as "
        "the run's launcher, so that a new service started with `python -m services.<name> --spec SPEC "
        "--credentials DIR/<name>.json --standalone --connect ENDPOINT` runs against recorded traffic. With "
        "--verify, re-decode the recorded "
        "admitted codewords through the run's codecs, Kalman filter and controller offline and check every "
        "estimate and control against the record."))
    rp.add_argument("file", type=Path, metavar="FILE")
    rp.add_argument("--verify", action="store_true", help="check the record offline instead of publishing")
    rp.add_argument("--exact", action="store_true",
                    help="with --verify: recomputed floats must match bit for bit, as they do on a machine with the "
                         "recording's CPU and BLAS kernels (default: within |Δ| <= 1e-9 (1 + |x|); codewords, "
                         "acknowledgements and counters are always compared exactly)")
    rp.add_argument("--speed", type=float, default=1.0, metavar="X", help="time factor; 0 = as fast as possible")
    rp.add_argument("--topics", default=None, metavar="A,B", help="topic prefixes to publish (default: all)")
    rp.add_argument("--loop", action="store_true", help="start over at the end, until Ctrl-C")
    rp.add_argument("--run-id", default=None, help="publish under this run id (default: the recorded one)")
    rp.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="endpoint to listen on (default tcp/127.0.0.1:7447)")
    rp.add_argument("--connect", action="append", default=None, metavar="ENDPOINT")
    rp.add_argument("--wait-for", action="append", default=None, metavar="SERVICE",
                    help="wait until this service is ready before publishing (repeatable)")
    rp.add_argument("--credentials", type=Path, default=None, metavar="DIR",
                    help="folder of the replayed run's credentials, <service>.json each, for --standalone services: "
                         "made (mode 0700) and filled if it has none (default: a temporary one, named on stderr)")
    rp.add_argument("--json", action="store_true")

    inf = sub.add_parser("info", help="summarize a recording: scenario, duration, channels, bits, metrics")
    inf.add_argument("file", type=Path, metavar="FILE")
    inf.add_argument("--json", action="store_true")

    scn = sub.add_parser("scenario", help="list presets or print one as TOML")
    scn_sub = scn.add_subparsers(dest="scn_cmd", metavar="ACTION")
    scn_sub.add_parser("list", help="list the presets")
    show = scn_sub.add_parser("show", help="print a preset or file as TOML that --scenario accepts back")
    show.add_argument("name", metavar="NAME|FILE")

    tr = sub.add_parser("train", help="train codecs and rate agents")
    tr_sub = tr.add_subparsers(dest="train_cmd", metavar="WHAT")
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
    tc.add_argument("--scenario", default="paper-single", metavar="NAME|FILE", help="(default: %(default)s)")
    tc.add_argument("--sensor", type=int, default=0, metavar="k", help="sensor index (default: %(default)s)")
    tc.add_argument("--arch", choices=("gru", "ae", "kgru", "kae"), default="gru",
                    help="the paper's GRU-AE or AE, or the Kalman-aided kgru / kae (default: %(default)s)")
    tc.add_argument("--data", choices=("auto", "offline", "closed-loop"), default="auto",
                    help="L1/L2 training data: offline uncompressed trajectories or closed-loop rollouts with the "
                         "codec in the loop (default auto: offline for gru/ae, closed loop for kgru/kae)")
    tc.add_argument("--level", choices=("L1", "L2", "L3"), default="L1", help="semantic level (default: %(default)s)")
    tc.add_argument("--size", choices=("small", "paper"), default="small",
                    help="widths: small 64/128/64 GRU 64, or the paper's 512/2048/512 GRU 512 (default: %(default)s)")
    tc.add_argument("--steps", type=int, default=None, metavar="N", help="optimizer steps (default: L1 300, L2 200, L3 300)")
    tc.add_argument("--batch", type=int, default=64, metavar="B", help="episodes per step (default: %(default)s)")
    tc.add_argument("--slots", type=int, default=100, metavar="T", help="slots per training rollout (default: %(default)s)")
    tc.add_argument("--base", choices=SKIP_SCHEMES, default=None,
                    help="kgru/kae: the classical code they start from (default: the best one on the level's metric, "
                         "as measured: with one sensor dpcm-alloc-l1 at L1, sdp-dpcm-l2 at L2, sdp-dpcm at L3; with "
                         "several dpcm)")
    tc.add_argument("--rates", default=None, metavar="r,r,...",
                    help="bits per element drawn for the training episodes (default: 1..6); a fraction below 1 "
                         "(closed loop only) is time-shared as `equal` shares a budget below one bit per element: "
                         "0.5 sends one bit every other slot. The held-out check always covers 1..6 and the "
                         "fractions given, so one codec still serves every rate")
    tc.add_argument("--burn-in", type=int, default=None, metavar="N",
                    help="the rollout window starts after at most N slots of the episode, run without gradient "
                         "(default: anywhere in the episode for gru/ae, 50 for kgru/kae)")
    tc.add_argument("--share", type=int, default=1, metavar="G",
                    help="closed loop: groups of G episodes of a batch share their channel states, link losses and "
                         "r (their plant and sensor noise stay their own), so the skip path's covariance work runs "
                         "once per group: about 1.7x the episode-slots per second at --batch 1024 --share 8 "
                         "(bench/train.py), with fewer distinct channel histories per step (default: %(default)s)")
    tc.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: L1 1e-3, L2/L3 3e-4)")
    tc.add_argument("--memory", choices=("beside", "path"), default=None,
                    help="kgru: its GRU beside the kae's network, adding a memory term that starts at zero, or in "
                         "its path, the head reading the GRU's state alone (default: beside for a kgru started "
                         "from a kae, else path, as the shipped kgru-l3 and paper-multi codecs)")
    tc.add_argument("--gate-episodes", type=int, default=128, metavar="E",
                    help="kgru/kae: paired episodes per rate of the gate that switches the corrections on where "
                         "they beat the skip path by 2 standard errors, of a seed of its own (default: %(default)s)")
    tc.add_argument("--eval-every", type=int, default=50, metavar="N", help="held-out evaluation + checkpoint period")
    tc.add_argument("--init", default="auto", metavar="auto|none|kae|PATH",
                    help="initial weights: auto = for gru/ae the level below's checkpoint of the same arch in --out "
                         "if there is one (L2 from L1, L3 from L2), for kgru/kae the skip path alone; none = random "
                         "(kgru/kae: the skip path); kae = for kgru the trained kae of the same level in --out; "
                         "PATH a checkpoint of the same arch, or for kgru a trained kae: the kgru then equals that "
                         "kae bit for bit at step 0 (default: %(default)s)")
    tc.add_argument("--seed", type=int, default=1, help="training seed (default: %(default)s)")
    tc.add_argument("--out", type=Path, default=None, metavar="DIR", help="models folder (default: the shipped models/)")
    tc.add_argument("--no-progress", action="store_true")
    rg = tr_sub.add_parser("regate", help="re-run the gate of a Kalman-aided codec or a cloned rate agent, "
                           "without retraining", description=(
        "Re-run the gate of trained checkpoints with the current rule, without retraining: the weights stay. "
        "A kgru / kae codec (s<k>.pt): its corrections go on at a rate only for a paired held-out gain above 2 "
        "standard errors, on the gate's own episodes its card names (a card from before them: 128 per rate of the "
        "gate's seed, not the episodes that picked its weights); its card's gate and heldout_eval are replaced. "
        "A rate agent cloned from a teacher (agent.pt): its grants are deployed at a "
        "budget only for a paired gain over the teacher above 2 standard errors, on 64 episodes per budget of "
        "the gate's own seed; at every other budget the teacher runs. Each card keeps the old gate and this "
        "command under `regated`. Examples: scc-net train regate scc_net/models/paper-single/kgru-l3/s0.pt; "
        "scc-net train regate scc_net/models/paper-multi/ppo-l3/agent.pt"))
    rg.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                    help="checkpoints (<models>/<scenario>/<scheme>/s<k>.pt or <models>/<scenario>/<agent>/agent.pt)")
    from scc_net.rate.ppo import add_train_rate_parser
    add_train_rate_parser(tr_sub)

    from scc_net.core.bound import add_bound_parser
    from scc_net.record.plots import add_plot_parser
    from scc_net.study.reproduce import add_reproduce_parser
    add_reproduce_parser(sub)
    from scc_net.record.viewer import add_view_parser
    add_plot_parser(sub)
    add_view_parser(sub)
    add_bound_parser(sub)
    return ap


def default_scheme(args: argparse.Namespace, scn) -> str:
    """--scheme as given; else a trained agent's training codecs; else dpcm."""
    if args.scheme is not None:
        return args.scheme
    from scc_net.rate.ppo import agent_path, is_agent, load_agent

    if args.policy and is_agent(args.policy):
        from scc_net.rate.envs import level_scheme

        meta = load_agent(agent_path(args.models, scn.name, args.policy), scn)[1]
        return level_scheme(meta["level"], meta["codecs"])
    return "dpcm"


def policy_name(args: argparse.Namespace) -> str:
    return args.policy or ("equal" if args.budget is not None and args.rate is None else "fixed")


def check_budget(args: argparse.Namespace) -> None:
    """--budget must be finite and non-negative for every policy (NaN would pass any range check)."""
    if args.budget is not None and not (math.isfinite(args.budget) and args.budget >= 0):
        raise ValueError(f"--budget: expected a finite, non-negative number of bits per slot, got {args.budget:g}")


def _check_flag(ok: bool, flag: str, expected: str, value) -> None:
    if not ok:
        raise ValueError(f"{flag} must be {expected}, got {value}")


def check_run_args(args: argparse.Namespace) -> None:
    """The flags `sim` and `run` share, checked before any work: `run` would otherwise start every service
    only to have each fail on the flag."""
    _check_flag(args.seed >= 0, "--seed", ">= 0", args.seed)
    if args.slots is not None:
        _check_flag(1 <= args.slots <= MAX_SLOTS, "--slots", f"in 1..{MAX_SLOTS} (scenario.MAX_SLOTS)", args.slots)
    check_budget(args)


def check_realtime_args(args: argparse.Namespace) -> None:
    """`run`'s own timing flags; `not` around each range also refuses NaN."""
    _check_flag(math.isfinite(args.time_scale) and args.time_scale > 0, "--time-scale", "a finite number > 0",
                args.time_scale)
    _check_flag(0 < args.deadline <= 1, "--deadline", "a fraction of the period in (0, 1]", args.deadline)


def parse_faults(specs: list[str], n_sensors: int) -> dict[str, str]:
    """--fault S=KIND by sensor index, each checked here, so no service fails on one later."""
    faults = {}
    for f in specs:
        s, _, kind = f.partition("=")
        name, _, value = kind.partition(":")
        try:
            number_ok = math.isfinite(float(value)) and float(value) >= 0 and (name != "late" or float(value) <= 1)
        except ValueError:
            number_ok = False
        if not (s.isdigit() and int(s) < n_sensors
                and (kind in ("garbage", "over-budget") or name in ("slow", "late") and number_ok)):
            raise ValueError(f"--fault {f!r}: expected S=garbage|over-budget|slow:SECONDS|late:P with S in "
                             f"0..{n_sensors - 1}, SECONDS a non-negative number and P a probability")
        faults[str(int(s))] = kind
    return faults


def run_sim(args: argparse.Namespace) -> dict:
    check_run_args(args)
    _check_flag(args.episodes >= 1, "--episodes", ">= 1", args.episodes)
    _check_flag(args.batch >= 1, "--batch", ">= 1", args.batch)
    scn = load(args.scenario)
    slots = scn.slots if args.slots is None else args.slots
    args.scheme = default_scheme(args, scn)
    system, policy = build(scn, args.scheme, args.policy, args.rate, args.budget, args.models, slots)
    paired = None if args.scheme == "uc" or args.no_paired else build(scn, "uc", rate=0)
    parts: list[Rollout] = []
    uc_cost: list[torch.Tensor] = []
    for first in range(0, args.episodes, args.batch):
        n = min(args.batch, args.episodes - first)
        tapes = draw_tapes(scn, args.seed, n, slots, first_episode=first)
        parts.append(rollout(system, policy, tapes, slots, progress=not args.no_progress))
        if paired is not None:  # the same noise, uncompressed: common random numbers
            uc_cost.append(rollout(*paired, tapes, slots, hash_codewords=False).cost)
    ro = Rollout(
        cost=torch.cat([p.cost for p in parts]), est=torch.cat([p.est for p in parts]),
        rec=torch.cat([p.rec for p in parts]), bits=torch.cat([p.bits for p in parts]),
        codewords=[w for p in parts for w in p.codewords], traj=None,
        downlink=torch.cat([p.downlink for p in parts]) if scn.downlink else None,
    )
    out = {"scenario": scn.name, "scheme": args.scheme, "policy": policy_name(args), "budget": system.budget,
           **metrics(ro, args.seed, slots)}
    if args.scheme == "uc":
        out |= {"lqr_cost_excess": 0.0, "lqr_cost_excess_sem": 0.0 if args.episodes > 1 else None}
    elif paired is not None:
        ex = ro.cost - torch.cat(uc_cost)
        out |= {"lqr_cost_excess": float(ex.mean()),
                "lqr_cost_excess_sem": float(ex.std() / len(ex) ** 0.5) if len(ex) > 1 else None}
    out["budget_met"] = bool(out["bits_per_slot"] <= system.budget * 1.01 + 1e-9) if system.budget > 0 else None
    return out


def run_emulation(args: argparse.Namespace) -> dict:
    import tomllib

    from scc_net.emulator.launcher import new_run_id, run
    from scc_net.emulator.service import RunSpec

    check_run_args(args)
    check_realtime_args(args)
    if args.rerun == "web":
        from scc_net.record.viewer import check_port_args
        check_port_args(args)  # before the slow part
    else:
        for flag, given in (("--port", args.port), ("--grpc-port", args.grpc_port), ("--open", args.open)):
            if given:
                raise ValueError(f"{flag}: only with --rerun web")
    scn = load(args.scenario)
    slots = scn.slots if args.slots is None else args.slots
    args.scheme = default_scheme(args, scn)
    system, _ = build(scn, args.scheme, args.policy, args.rate, args.budget, args.models, slots)  # validates it all
    faults = parse_faults(args.fault, scn.S)
    run_id = new_run_id(args.scheme, args.seed)
    record = None if args.no_record else str(args.record or args.out / run_id / "run.mcap")
    spec = RunSpec(
        run_id=run_id, record=record, scenario=tomllib.loads(dumps(scn)), scheme=args.scheme,
        policy=args.policy, rate=args.rate, budget=args.budget, slots=slots, seed=args.seed, mode=args.mode,
        time_scale=args.time_scale, deadline=args.deadline, connect=args.connect or [], faults=faults,
        over_budget=args.over_budget, models=str(args.models.resolve()) if args.models else None,
    )
    from scc_net.record.rerun_server import signals_interrupt

    with signals_interrupt():  # SIGTERM/SIGHUP (kill, a closed terminal) unwind as Ctrl-C does: services stopped
        return _run_with_view(args, spec, scn, system, run)


def _run_with_view(args: argparse.Namespace, spec, scn, system, run) -> dict | None:
    """The run, streamed to Rerun with --rerun; with --rerun web, serve the view after it until Ctrl-C."""
    live = None
    if args.rerun:
        from scc_net.record.rerun_live import LiveView
        live = LiveView(spec, scn, mode=args.rerun, web_port=args.port,
                        grpc_port=args.grpc_port if args.rerun == "web" else None)
        if live.server is not None:
            print(f"rerun: {live.url}", file=sys.stderr, flush=True)
    try:
        out = run(spec, args.out, listen=args.listen, progress=not args.no_progress, live=live, external=args.external,
                  zenohd=args.zenohd)
        m = {"scenario": scn.name, "scheme": args.scheme, "policy": policy_name(args), "budget": system.budget, **out}
        for name, st in m.get("stalls", {}).items():
            at = "" if st["from_slot"] is None else f" from slot {st['from_slot']}"
            print(f"scc-net: warning: {name} stood still for {st['seconds']:.1f} s{at} (stopped or starved); "
                  f"estimates late: {m['estimates_late']}, controls missed: {m['controller_missed']}, plant coasted: "
                  f"{m['control_misses']} slots", file=sys.stderr)
        m["budget_met"] = bool(m["bits_per_slot"] <= system.budget * 1.01 + 1e-9) if system.budget > 0 else None
        if live is not None and live.server is not None:  # show the result, then keep serving the view
            _emit(m, args.json)
            from scc_net.record.viewer import announce
            live.close(keep_serving=True)
            announce(live.server, "rerun", args.open)
            live.wait()
            return None
        return m
    finally:
        if live is not None:
            live.close()


def _say_machine(made: dict | None, exact: bool) -> None:
    """One line when the floats were made with other kernels than this machine's (so they differ in last bits)."""
    from scc_net.core.provenance import describe, machine, same_machine
    from scc_net.record.replay import RTOL

    here = machine()
    if made and same_machine(made, here):
        return
    where = f"on {describe(made)}" if made else "on a machine it does not name"
    how = "bit for bit (--exact): expect last-bit mismatches" if exact else f"within |Δ| <= {RTOL:g} (1 + |x|)"
    print(f"scc-net: note: recorded {where}; verifying on {describe(here)}, recomputed floats {how}",
          file=sys.stderr)


def check_recording(path: Path) -> None:
    """FILE of `replay`, `replay --verify` and `info`: an existing file, or one line saying what it is instead."""
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, expected an MCAP file (a run folder's is run.mcap)")
    if not path.is_file():
        raise ValueError(f"{path}: no such file")


def run_recording_cmd(args: argparse.Namespace) -> int:
    from scc_net.record import recording
    from scc_net.record import replay

    check_recording(args.file)
    if args.cmd == "replay" and args.exact and not args.verify:
        raise ValueError("--exact is a way to --verify: give both")
    if args.cmd == "info" or args.verify:  # one pass over the file, a slot at a time
        rec = recording.Stream(args.file)
        m = replay.info(rec) if args.cmd == "info" else replay.verify(rec, exact=args.exact)
        if args.cmd == "replay":
            _say_machine(rec.metadata.get("machine"), args.exact)
    else:
        rec = recording.read(args.file)
        topics = args.topics.split(",") if args.topics else None
        m = {"published": replay.replay(rec, args.speed, topics, args.loop, args.run_id, args.listen, args.connect,
                                        args.wait_for, args.credentials)}
    if rec.damaged:
        print(f"scc-net: {'error' if args.cmd == 'replay' and args.verify else 'warning'}: {args.file} is "
              f"{rec.truncated}", file=sys.stderr)
    elif rec.truncated:
        print(f"scc-net: warning: {args.file} is incomplete: {rec.truncated}; "
              f"using the {rec.complete_slots} complete slots", file=sys.stderr)
    _emit(m, args.json)
    return 0 if m.get("ok", True) else 1


def cmd_train(args: argparse.Namespace, argv: list[str]) -> int:
    from scc_net.codecs.models import DEFAULT_MODELS
    from scc_net.study.train import TrainConfig, train_codec

    if args.train_cmd == "rate":
        from scc_net.rate.ppo import cmd_train_rate
        return cmd_train_rate(args, argv)
    if args.train_cmd == "regate":
        from scc_net.study.train import regate
        torch.set_num_threads(1)  # small nets: threads cost more than they give
        for path in args.paths:
            if path.name == "agent.pt":
                from scc_net.rate.ppo import regate as regate_agent
                card = regate_agent(path, argv=["train", "regate", str(path)])
                print(json.dumps({"path": str(path), "on": [b for b, g in card["gate"]["budgets"].items() if g["on"]]}),
                      flush=True)
                continue
            card = regate(path, argv=["train", "regate", str(path)])
            print(json.dumps({"path": str(path), "on": [int(r) for r, g in card["gate"].items() if g["on"]],
                              "before": None if card["regated"]["gate_before"] is None else
                              [int(r) for r, g in card["regated"]["gate_before"].items() if g["on"]]}), flush=True)
        return 0
    if args.train_cmd != "codec":
        raise ValueError("train: expected `scc-net train codec|regate|rate ...` (see --help)")
    if args.size == "small":
        torch.set_num_threads(1)  # small nets: threads cost more than they give
    cfg = TrainConfig(scenario=args.scenario, sensor=args.sensor, arch=args.arch, level=args.level, size=args.size,
                      steps=args.steps, seed=args.seed, batch=args.batch, slots=args.slots, lr=args.lr,
                      eval_every=args.eval_every, init=args.init, data=args.data,
                      burn_in=args.burn_in, base=args.base, share=args.share, gate_episodes=args.gate_episodes,
                      memory=args.memory,
                      rates=None if args.rates is None else _float_list(args.rates, "--rates"))
    card = train_codec(cfg, args.out or DEFAULT_MODELS, progress=not args.no_progress, argv=argv)
    print(json.dumps({k: card[k] for k in ("scheme", "scenario", "sensor", "steps", "wall_time_s", "parameters",
                                           "final_heldout_loss")}))
    return 0


def _float_list(text: str, flag: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{flag}: expected comma-separated numbers, got {text!r}") from None


def _json_safe(v):
    """NaN and ±inf as null: JSON has no such numbers, and Python's json would print them bare."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def _emit(m: dict, as_json: bool) -> None:
    print(json.dumps(_json_safe(m), allow_nan=False), flush=True) if as_json else _print_table(m)


def _print_table(m: dict) -> None:
    w = max(len(k) for k in m)
    for k, v in m.items():
        if isinstance(v, float):
            v = f"{v:.6g}"
        elif isinstance(v, list) and all(isinstance(a, (int, float)) for a in v):
            v = "[" + ", ".join(f"{a:.4g}" for a in v) + "]"
        elif isinstance(v, (list, dict)):
            v = json.dumps(v)
        print(f"{k:<{w}}  {v}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    try:
        if args.cmd == "plot":
            from scc_net.record.plots import cmd_plot
            return cmd_plot(args)
        if args.cmd == "view":
            from scc_net.record.viewer import cmd_view
            return cmd_view(args)
        if args.cmd == "bound":
            from scc_net.core.bound import cmd_bound
            return cmd_bound(args)
        if args.cmd == "reproduce":
            from scc_net.study.reproduce import cmd_reproduce
            return cmd_reproduce(args)
        if args.cmd == "train":
            return cmd_train(args, list(argv) if argv is not None else sys.argv[1:])
        if args.cmd in ("sim", "run"):
            m = run_sim(args) if args.cmd == "sim" else run_emulation(args)
            if m is not None:
                _emit(m, args.json)
        elif args.cmd in ("replay", "info"):
            return run_recording_cmd(args)
        elif args.cmd == "scenario":
            if args.scn_cmd == "show":
                sys.stdout.write(dumps(load(args.name)))
            else:
                print("\n".join(PRESETS))
        else:
            ap.print_help()
        return 0
    except (ScenarioError, ValueError, RuntimeError, TimeoutError) as e:
        print(f"scc-net: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("scc-net: interrupted", file=sys.stderr)
        return 130
