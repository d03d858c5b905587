"""The Rerun web view as a user meets it: `scc-net view --web` and `scc-net run --rerun web` in headless Chromium.

Each test starts the command on non-default ports, waits for the render, checks from the
screenshot's pixels that the panels show data, that no request left 127.0.0.1 and that the page
raised no error, then stops the command with SIGTERM and checks that no `rerun` is left.

Needs Debian's chromium (`.ci/run` installs it) and playwright (the `test` extra); no
`playwright install`. Rerun's page renders on WebGL2 through SwiftShader: the first frame with data
takes about 20 s on 2 cores, so the page is polled.
"""
from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

from scc_net import rerun_convert as conv
from scc_net.recording import SAMPLES
from scc_net.rerun_server import free_port, port_free, rerun_executable

CHROMIUM = Path("/usr/bin/chromium")
SAMPLE = SAMPLES / "paper-multi-dpcm-b6.mcap"
W, H = 1280, 800
RENDER_TIMEOUT = 150.0  # breaks off as soon as the panels show data (about 20 s on an idle 2-core machine)

if not CHROMIUM.exists():
    pytest.skip(f"{CHROMIUM} not found: apt-get install chromium (as .ci/run does)", allow_module_level=True)
playwright = pytest.importorskip("playwright.sync_api", reason="playwright missing: pip install -e '.[test]'")


def _near(a: np.ndarray, rgb: tuple[int, int, int], tol: int = 45) -> np.ndarray:
    return np.abs(a - np.array(rgb)).sum(axis=2) < tol


def _panels(a: np.ndarray, S: int) -> dict[str, np.ndarray]:
    """The screenshot cut along the blueprint's shares (rerun_convert.blueprint), between the top bar
    and the collapsed time panel: the plane, the middle of the bits' and the noise strips' bands on
    the left, the middle of each time series' band (and its y labels) on the right."""
    top, bottom = 40, H - 35
    split = int(W * conv.COLUMN_SHARES[0] / sum(conv.COLUMN_SHARES))

    def bands(shares) -> list[tuple[int, int]]:
        sh = np.array(shares, dtype=float)
        e = top + (bottom - top) * np.concatenate([[0], np.cumsum(sh) / sh.sum()])
        return [(int(lo), int(hi)) for lo, hi in zip(e[:-1], e[1:])]

    def middle(lo: int, hi: int) -> slice:
        return slice(int(lo + 0.2 * (hi - lo)), int(hi - 0.2 * (hi - lo)))

    plane, bits, noise = bands(conv.left_shares(S))
    out = {"plane": a[plane[0] + 25:plane[1] - 5, :split - 5], "bits": a[middle(*bits), 40:split - 5],
           "noise": a[middle(*noise), :split - 5]}
    for name, (lo, hi) in zip(("queue", "cost", "error"), bands(conv.SERIES_SHARES)):
        out[name] = a[middle(lo, hi), split + 40:]
        # the y axis's labels above "0": below the title bar, above the "0" label and the x axis
        out[name + " y labels"] = a[lo + 30:hi - 25, split + 2:split + 30]
    return out


def _shows_data(png: bytes, S: int) -> dict[str, int]:
    """Pixel counts that say each panel has drawn its data."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    p = _panels(a, S)
    return {
        "ctl path": int(_near(p["plane"], conv.COLORS["ctl", "true"]).sum()),
        "unctl path": int(_near(p["plane"], conv.COLORS["unctl", "true"]).sum()),
        "cost line": int(_near(p["cost"], conv.CTL).sum()),
        "noise strips": int((_near(p["noise"], conv.GOOD, 20) | _near(p["noise"], conv.BAD, 20)).sum()),
        # a plot too short for its axis keeps only its "0" label: count the text of the others
        "cost y labels": int((p["cost y labels"].sum(axis=2) < 350).sum()),
    }


NEEDED = {"ctl path": 300, "unctl path": 300, "cost line": 60, "noise strips": 3000, "cost y labels": 15}


def _rerun_left(grpc_port: int) -> list[str]:
    """Command lines of `rerun` processes still serving grpc_port."""
    exe, left = rerun_executable(), []
    for d in Path("/proc").iterdir():
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        args = [c.decode(errors="replace") for c in cmd if c]
        if args and args[0] == exe and str(grpc_port) in args:
            left.append(" ".join(args))
    return left


def _url_from(proc: subprocess.Popen, timeout: float, stderr: bool = False) -> str:
    """The page's URL: the first line of stdout that is one (or of stderr, after "rerun: ")."""
    stream, prefix = (proc.stderr, "rerun: ") if stderr else (proc.stdout, "")
    deadline = time.time() + timeout
    while time.time() < deadline:
        line = stream.readline()
        if not line:
            if proc.poll() is not None:
                raise AssertionError(f"exited with {proc.returncode}: {proc.stderr.read()}")
            continue
        if line.startswith(prefix + "http://127.0.0.1:"):
            return line[len(prefix):].strip()
    raise AssertionError("no URL printed")


def _check_in_browser(url: str, S: int) -> dict[str, int]:
    """Open url, poll until every panel shows data; fail on page errors or a request off 127.0.0.1."""
    requests: list[str] = []
    errors: list[str] = []
    console: list[str] = []
    with playwright.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                     args=["--disable-gpu", "--enable-unsafe-swiftshader"])
        try:
            page = browser.new_page(viewport={"width": W, "height": H})
            page.on("request", lambda r: requests.append(r.url))
            page.on("pageerror", lambda e: errors.append(str(e)))
            # Rerun logs every shader compilation at type "debug": keep the rest, to show on a failure
            page.on("console", lambda m: m.type != "debug" and console.append(f"{m.type}: {m.text[:160]}"))
            page.goto(url + "&renderer=webgl")  # WebGPU on SwiftShader crashes the viewer
            t0, counts = time.time(), {}
            while time.time() - t0 < RENDER_TIMEOUT and not errors:
                time.sleep(2.0)
                shot = page.screenshot()
                counts = _shows_data(shot, S)
                if all(counts[k] >= n for k, n in NEEDED.items()):
                    break
            else:
                Path(os.environ.get("SCC_NET_SHOT", "/tmp/scc-net-view-failed.png")).write_bytes(shot)
        finally:
            browser.close()
    assert not errors, errors
    assert all(counts[k] >= n for k, n in NEEDED.items()), (counts, NEEDED, console[-15:])
    off = [u for u in requests if urlsplit(u).scheme in ("http", "https", "ws", "wss")
           and urlsplit(u).hostname != "127.0.0.1"]
    assert not off, off
    assert any(f":{urlsplit(url).port}/" in u for u in requests)
    return counts


def _stop(proc: subprocess.Popen, grpc_port: int, web_port: int) -> None:
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0, proc.stderr.read()
    assert _rerun_left(grpc_port) == []
    assert port_free(web_port) and port_free(grpc_port)


def _start(args: list[str], tmp_path: Path) -> subprocess.Popen:
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "scc_net", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)


def test_view_web_in_chromium(tmp_path):
    web, grpc = free_port(), free_port()
    proc = _start(["view", str(SAMPLE), "--web", "--port", str(web), "--grpc-port", str(grpc)], tmp_path)
    try:
        url = _url_from(proc, 60)
        assert url.startswith(f"http://127.0.0.1:{web}/") and f"%3A{grpc}%2F" in url
        _check_in_browser(url, S=4)
    finally:
        if proc.poll() is None:
            _stop(proc, grpc, web)
    assert proc.returncode == 0


def test_live_run_web_in_chromium(tmp_path):
    web, grpc = free_port(), free_port()
    proc = _start(["run", "--scenario", "paper-multi", "--budget", "6", "--slots", "30", "--out", str(tmp_path),
                   "--no-progress", "--rerun", "web", "--port", str(web), "--grpc-port", str(grpc)], tmp_path)
    try:
        url = _url_from(proc, 60, stderr=True)  # printed as the run starts: watch it live
        _check_in_browser(url, S=4)
        assert _url_from(proc, 60) == url  # on stdout once the run is over and the view is served on
    finally:
        if proc.poll() is None:
            _stop(proc, grpc, web)
    assert proc.returncode == 0
