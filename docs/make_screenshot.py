"""Screenshot of a recording in the Rerun web viewer (docs/rerun-view.png), with headless Chromium.

    .venv/bin/scc-net run --scenario paper-multi --slots 300 --budget 6 --json --no-progress
    .venv/bin/python docs/make_screenshot.py recordings/<run-id>/run.mcap [--out docs/rerun-view.png]

The README's screenshot is the default 1280x800 window; `--size 1000x650` shows the smallest window
the layout is made for (`rerun_convert.SMALL_PANEL_HEIGHT`), `--size 1920x1080` a full HD screen.

Needs Debian's `chromium` (apt-get install chromium) and `playwright` (the `test` extra:
.venv/bin/pip install -e '.[test]'; no `playwright install`: the system browser is used). Everything
stays on 127.0.0.1: `scc_net.record.rerun_server.WebServer` serves the viewer and the data, as
`scc-net view --web` does, and Chromium renders on WebGL2 through SwiftShader. The first render takes ~20 s on 2 cores, so the page is polled until the plane's
trajectory colours show up and two screenshots in a row agree.
"""
from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from scc_net.record.rerun_convert import COLORS, convert, layout_of
from scc_net.record.rerun_server import WebServer

CHROMIUM = "/usr/bin/chromium"


def _marks(png: bytes) -> int:
    """Pixels in the controlled objects' true-trajectory colour (the plane has rendered)."""
    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(a - np.array(COLORS["controlled", "true"])).sum(axis=2) < 40).sum())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", type=Path, help="run.mcap (or .rrd)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "rerun-view.png")
    ap.add_argument("--size", default="1280x800", help="viewport WxH (default: %(default)s)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the render")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    rrd = convert(args.file)
    w, h = (int(v) for v in args.size.split("x"))
    with WebServer() as server:
        server.push(rrd, layout_of(rrd))
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                        args=["--disable-gpu", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": w, "height": h})
            page.on("pageerror", lambda e: print(f"pageerror: {e}", file=sys.stderr))
            page.goto(server.url + "&renderer=webgl")
            t0, last, shot = time.time(), None, None
            while time.time() - t0 < args.timeout:
                time.sleep(3.0)
                shot = page.screenshot()
                n = _marks(shot)
                print(f"{time.time() - t0:5.1f} s: {n} trajectory pixels", file=sys.stderr)
                if n > 200 and last is not None and abs(n - last) <= 0.02 * n:
                    break
                last = n
            else:
                print("warning: timed out waiting for a stable render; saving the last frame", file=sys.stderr)
            browser.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(shot)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
