"""`scc-net plot`: the figures of a recorded run (`scc_net.record.plots`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_plot_parser(subparsers) -> argparse.ArgumentParser:
    """Register `plot` on the subparsers of `scc-net`; returns its parser."""
    p = subparsers.add_parser("plot", help="figures of a recorded run (PNG)", description=(
        "Read an MCAP recording of `scc-net run` and write trajectories.png (true, estimated and desired "
        "paths of the objects in the plane, every other object's states over time), bits.png (bits granted and "
        "admitted per sensor with the noise state, and the virtual queue) and cost.png (per-slot LQR cost and estimation error). A truncated recording is "
        "plotted up to its last complete slot."))
    p.add_argument("file", type=Path, metavar="FILE", help="a run.mcap, or a run folder holding one")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="folder for the PNG files (default: the recording's folder; for a shipped sample, "
                        "~/.cache/scc-net/samples/NAME/)")
    return p


def cmd_plot(args: argparse.Namespace) -> int:
    """`scc-net plot`: write the figures and print their paths; 2 and one line on stderr if FILE won't do."""
    from scc_net.record.plots import plot_recording  # matplotlib: only for this command
    from scc_net.record.recording import output_dir, read

    path = Path(args.file)
    if path.is_dir() and (path / "run.mcap").is_file():
        path = path / "run.mcap"
    try:
        if path.is_dir():
            raise ValueError(f"{path}: a folder without run.mcap")
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        rec = read(path)
        if rec.truncated:
            print(f"scc-net: warning: {path}: truncated recording, plotting {rec.complete_slots} complete slots "
                  f"({rec.truncated})", file=sys.stderr)
        written = plot_recording(rec, args.out if args.out is not None else output_dir(path))
    except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
        msg = str(e) if isinstance(e, ValueError) else f"{path}: {type(e).__name__}: {e}"
        print(f"scc-net: error: {msg}", file=sys.stderr)
        return 2
    for w in written:
        print(w)
    return 0
