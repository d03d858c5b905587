"""The `scc-net` command's entry point: for `run`, start the services' fork server before importing the CLI.

Importing the CLI (torch, scipy, python-control) takes about 4 s here; the fork server
(`scc_net.emulator.spawn`) imports the same for the services. Started first, the two overlap.
"""
from __future__ import annotations

import sys


def main() -> int:
    if sys.argv[1:2] == ["run"]:
        from scc_net.emulator.spawn import warm

        warm()
    from scc_net.cli.main import main as cli_main

    return cli_main()
