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
import sys
from typing import Sequence

from scc_net import __version__
from scc_net.cli import compare, recordings, scenario, simulate, train
from scc_net.core.scenario import ScenarioError


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="scc-net", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"scc-net {__version__}")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")
    simulate.add_sim_parser(sub)
    simulate.add_run_parser(sub)
    recordings.add_replay_parser(sub)
    recordings.add_info_parser(sub)
    scenario.add_scenario_parser(sub)
    train.add_train_parser(sub)

    from scc_net.core.bound import add_bound_parser
    from scc_net.record.plots import add_plot_parser
    from scc_net.record.viewer import add_view_parser
    from scc_net.study.reproduce import add_reproduce_parser
    add_reproduce_parser(sub)
    add_plot_parser(sub)
    add_view_parser(sub)
    add_bound_parser(sub)
    compare.add_compare_parser(sub)
    return ap


def _command(ap: argparse.ArgumentParser, args: argparse.Namespace, argv: list[str]) -> int:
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
    if args.cmd == "compare":
        return compare.cmd_compare(args)
    commands = {"train": lambda a: train.cmd_train(a, argv), "sim": simulate.cmd_sim, "run": simulate.cmd_run,
                "replay": recordings.run_recording_cmd, "info": recordings.run_recording_cmd,
                "scenario": scenario.cmd_scenario}
    if args.cmd not in commands:
        ap.print_help()
        return 0
    return commands[args.cmd](args)


def main(argv: Sequence[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    try:
        return _command(ap, args, list(argv) if argv is not None else sys.argv[1:])
    except (ScenarioError, ValueError, RuntimeError, TimeoutError) as e:
        print(f"scc-net: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("scc-net: interrupted", file=sys.stderr)
        return 130
