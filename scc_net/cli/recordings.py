"""`scc-net replay` (republish a recording onto Zenoh, or --verify it offline) and `scc-net info`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scc_net.cli.output import emit


def add_replay_parser(sub) -> None:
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


def add_info_parser(sub) -> None:
    inf = sub.add_parser("info", help="summarize a recording: scenario, duration, channels, bits, metrics")
    inf.add_argument("file", type=Path, metavar="FILE")
    inf.add_argument("--json", action="store_true")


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
    emit(m, args.json)
    return 0 if m.get("ok", True) else 1
