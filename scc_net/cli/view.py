"""`scc-net view`: a recording in the Rerun viewer, native or served to a browser on 127.0.0.1.

The work is done in `scc_net.record`: `rerun_convert` (MCAP -> .rrd, entities, layout), `rerun_server` (the
served viewer's lifecycle), `rerun_live` (`scc-net run --rerun`); this module is their command line.
"""
from __future__ import annotations

import argparse
import sys
import webbrowser
from pathlib import Path

from scc_net.record.rerun_convert import convert, layout_of
from scc_net.core.interrupt import signals_interrupt
from scc_net.record.rerun_server import WebServer, check_ports, spawn_native


def add_port_args(p: argparse.ArgumentParser) -> None:
    """--port, --grpc-port and --open, shared by `view --web` and `run --rerun web`."""
    p.add_argument("--port", type=int, default=0, metavar="P",
                   help="web viewer port on 127.0.0.1 (default: a free one; the URL is printed)")
    p.add_argument("--grpc-port", type=int, default=0, metavar="Q",
                   help="gRPC port the web viewer reads the data from (default: a free one)")
    p.add_argument("--open", action="store_true", help="open the web viewer in the default browser")


def check_port_args(args: argparse.Namespace) -> None:
    """Fail at once, naming the flag, if --port or --grpc-port is taken (before any slow work)."""
    check_ports(**{"--port": args.port, "--grpc-port": args.grpc_port})


def announce(server: WebServer, who: str, open_browser: bool) -> None:
    """Print the page's URL on stdout (and how to stop on stderr); open it only when asked."""
    print(server.url, flush=True)
    print(f"{who}: serving the Rerun web viewer on 127.0.0.1 until Ctrl-C (or SIGTERM)", file=sys.stderr, flush=True)
    if open_browser:
        webbrowser.open(server.url)


def add_view_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("view", help="show a recording in the Rerun viewer", description=(
        "Convert a recording (run.mcap, as `scc-net run` writes it) to a Rerun .rrd and open it: in the native "
        "viewer, or with --web in the Rerun web viewer served on 127.0.0.1 until Ctrl-C or SIGTERM; the page "
        "makes no request off 127.0.0.1. A truncated recording converts up to its last complete slot. An .rrd "
        "file is opened as it is."))
    p.add_argument("file", type=Path, metavar="FILE", help="run.mcap (or an .rrd to open as is)")
    p.add_argument("--rrd", type=Path, default=None, metavar="OUT",
                   help="where to write the .rrd (default: next to FILE, FILE with suffix .rrd; for a shipped "
                        "sample, ~/.cache/scc-net/samples/NAME/)")
    p.add_argument("--no-open", action="store_true", help="only write the .rrd")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of the native one")
    add_port_args(p)
    return p


def serve(rrd: Path, web_port: int, grpc_port: int, open_browser: bool) -> None:
    """Serve an .rrd until Ctrl-C, SIGTERM or SIGHUP; the server is stopped whichever comes."""
    with signals_interrupt():
        server = WebServer(web_port, grpc_port)
        try:
            server.push(rrd, layout_of(rrd))
            announce(server, "scc-net view", open_browser)
            server.wait()
        except KeyboardInterrupt:
            pass
        finally:
            server.stop()


def cmd_view(args: argparse.Namespace) -> int:
    try:
        if args.web:
            check_port_args(args)
        rrd = convert(args.file, args.rrd)
        if args.no_open:
            return 0
        if args.web:
            serve(rrd, args.port, args.grpc_port, args.open)
            return 0
        spawn_native(rrd)
        print(f"scc-net view: opened {rrd} in the Rerun viewer", file=sys.stderr)
        return 0
    except (ValueError, RuntimeError, TimeoutError, OSError) as e:
        print(f"scc-net view: error: {e}", file=sys.stderr)
        return 2
