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
from scc_net.cli import bound, compare, plot, recordings, reproduce, scenario, simulate, train, view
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
    reproduce.add_reproduce_parser(sub)
    plot.add_plot_parser(sub)
    view.add_view_parser(sub)
    bound.add_bound_parser(sub)
    compare.add_compare_parser(sub)
    return ap


def _command(ap: argparse.ArgumentParser, args: argparse.Namespace, argv: list[str]) -> int:
    commands = {"train": lambda a: train.cmd_train(a, argv), "sim": simulate.cmd_sim, "run": simulate.cmd_run,
                "replay": recordings.run_recording_cmd, "info": recordings.run_recording_cmd,
                "scenario": scenario.cmd_scenario, "plot": plot.cmd_plot, "view": view.cmd_view,
                "bound": bound.cmd_bound, "reproduce": reproduce.cmd_reproduce, "compare": compare.cmd_compare}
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
