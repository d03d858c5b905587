"""`scc-net sim` (in-process, batched) and `scc-net run` (multi-process over Zenoh): the same closed loop, the same
metrics."""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import torch

from scc_net.cli.args import defaults
from scc_net.cli.output import emit
from scc_net.codecs import registry as codecs_registry
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import MAX_SLOTS, PRESETS, dumps, load
from scc_net.core.sim import Rollout, metrics, rollout
from scc_net.rate import registry as rate_registry
from scc_net.rate.assemble import build


@dataclasses.dataclass
class SimConfig:
    """`scc-net sim`'s evaluation: what its flags default to (the scene, scheme and policy are `add_run_args`')."""

    episodes: int = 20
    batch: int = 256  # episodes stepped together
    seed: int = 0


def add_run_args(p: argparse.ArgumentParser) -> None:
    """Arguments shared by `sim` and `run`."""
    p.add_argument("--scenario", default="paper-multi", metavar="NAME|FILE",
                   help=f"preset ({', '.join(PRESETS)}) or a TOML file (default: %(default)s)")
    p.add_argument("--scheme", default=None, metavar="S",
                   help=f"{codecs_registry.HELP} (default: dpcm, or with --policy ppo-l* the codecs its agent was "
                        "trained with)")
    p.add_argument("--models", type=Path, default=None, metavar="DIR",
                   help="trained checkpoints for the learned schemes (default: the shipped models/)")
    p.add_argument("--policy", default=None, metavar="P",
                   help=f"{rate_registry.HELP} (default: fixed with --rate, equal with --budget)")
    p.add_argument("--rate", type=int, default=None, metavar="r",
                   help="bits per latent element for every sensor, 0..6 (policy fixed; default 2)")
    p.add_argument("--budget", type=float, default=None, metavar="R",
                   help="long-term budget in bits per slot over all sensors (policy equal)")
    p.add_argument("--slots", type=int, default=None, metavar="N", help="slots per episode (default: the scenario's)")
    p.add_argument("--seed", type=int, default=SimConfig.seed,
                   help="run seed; every random stream derives from it (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def add_sim_parser(sub) -> None:
    sim = sub.add_parser("sim", help="batched in-process simulation", description=(
        "Simulate E episodes of the closed loop in one batched torch rollout and print "
        "lqr_cost (true tracking cost of the controlled vehicle per slot), est_mse, rec_mse, bits and "
        "the SHA-256 of every codeword. Same seed, same codewords, same trajectory."))
    add_run_args(sim)
    d = defaults(SimConfig)
    sim.add_argument("--episodes", type=int, default=d["episodes"], metavar="E", help="episodes (default: %(default)s)")
    sim.add_argument("--batch", type=int, default=d["batch"], metavar="B",
                     help="episodes stepped together (default: %(default)s)")
    sim.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    sim.add_argument("--no-paired", action="store_true",
                     help="skip the uncompressed run on the same noise behind lqr_cost_excess (cost minus uc's)")


def add_run_parser(sub) -> None:
    from scc_net.emulator.service import RunSpec

    d = defaults(RunSpec)
    run = sub.add_parser("run", help="multi-process emulation over Zenoh", description=(
        "Spawn the plant, the sensors (one process each, or several to a process with many), the link shim, "
        "fusion, controller and rate agent as separate services talking over Zenoh, run one episode and print "
        "the same metrics as `scc-net sim --episodes 1` plus the link shim's per-sensor counters under `shim`. The transport is a star: the launcher is the "
        "run's Zenoh router (with --zenohd, your zenohd is) and each service an authenticated client of it on "
        "explicit endpoints, loopback by default (--listen, --connect), with multicast scouting off."))
    add_run_args(run)
    run.add_argument("--mode", choices=("lockstep", "realtime"), default=d["mode"],
                     help="lockstep: each slot completes before the next (deterministic, fast); "
                          "realtime: a slot every dt x time-scale seconds (default: %(default)s)")
    run.add_argument("--time-scale", type=float, default=d["time_scale"], metavar="X",
                     help="realtime slot period = dt x X seconds (default: %(default)s)")
    run.add_argument("--deadline", type=float, default=d["deadline"], metavar="F",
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
    run.add_argument("--sensors-per-process", type=int, default=None, metavar="K",
                     help="sensors one process hosts, each still a service of its own (its own Zenoh session, "
                          "credentials and key space): many sensors then cost fewer interpreters (default: one each "
                          "up to 4 processes a core, then as many as keep it at that)")
    run.add_argument("--fault", action="append", default=[], metavar="S=KIND",
                     help="inject a sensor fault: garbage, over-budget, slow:SECONDS (every codeword that late) or "
                          "late:P (realtime: each codeword past its deadline with probability P) (repeatable)")
    run.add_argument("--over-budget", choices=("drop", "truncate"), default=d["over_budget"],
                     help="link shim's action on over-budget codewords (truncate: prefix-decodable codecs only)")
    run.add_argument("--record", type=Path, default=None, metavar="PATH",
                     help="MCAP file for every message and state (default: <out>/<run-id>/run.mcap)")
    run.add_argument("--no-record", action="store_true", help="run without the recorder")
    run.add_argument("--rerun", nargs="?", const="spawn", choices=("spawn", "web"), default=None,
                     help="stream the run to Rerun: a native viewer (default) or the web viewer on 127.0.0.1, "
                          "served after the run until Ctrl-C or SIGTERM (--port, --grpc-port, --open)")
    from scc_net.cli.view import add_port_args
    add_port_args(run)
    run.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def default_scheme(args: argparse.Namespace, scn) -> str:
    """--scheme as given; else a trained agent's training codecs; else dpcm."""
    if args.scheme is not None:
        return args.scheme
    if args.policy and rate_registry.is_agent(args.policy):
        from scc_net.rate.agent import agent_path, load_agent

        meta = load_agent(agent_path(args.models, scn.name, args.policy), scn)[1]
        return rate_registry.level_scheme(meta["level"], meta["codecs"])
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
    if args.sensors_per_process is not None:
        _check_flag(args.sensors_per_process >= 1, "--sensors-per-process", ">= 1", args.sensors_per_process)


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
        from scc_net.cli.view import check_port_args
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
        sensors_per_process=args.sensors_per_process,
    )
    from scc_net.core.interrupt import signals_interrupt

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
            emit(m, args.json)
            from scc_net.cli.view import announce
            live.close(keep_serving=True)
            announce(live.server, "rerun", args.open)
            live.wait()
            return None
        return m
    finally:
        if live is not None:
            live.close()


def cmd_sim(args: argparse.Namespace) -> int:
    emit(run_sim(args), args.json)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    m = run_emulation(args)
    if m is not None:  # None: --rerun web printed it before serving the view
        emit(m, args.json)
    return 0
