"""`scc-net scenario`: list the presets, or print one as TOML that --scenario accepts back."""
from __future__ import annotations

import argparse
import sys

from scc_net.core.scenario import PRESETS, dumps, load


def add_scenario_parser(sub) -> None:
    scn = sub.add_parser("scenario", help="list presets or print one as TOML")
    scn_sub = scn.add_subparsers(dest="scn_cmd", metavar="ACTION")
    scn_sub.add_parser("list", help="list the presets")
    show = scn_sub.add_parser("show", help="print a preset or file as TOML that --scenario accepts back")
    show.add_argument("name", metavar="NAME|FILE")


def cmd_scenario(args: argparse.Namespace) -> int:
    if args.scn_cmd == "show":
        sys.stdout.write(dumps(load(args.name)))
    else:
        print("\n".join(PRESETS))
    return 0
