"""The Rerun web view as a user meets it: `scc-net view --web` and `scc-net run --rerun web` in headless Chromium.

Each test starts the command on non-default ports, waits for the render, checks from the
screenshot's pixels that the panels show data (cut along the blueprint's own layout), that no
request left 127.0.0.1 and that the page raised no error, then stops the command with SIGTERM and
checks that no `rerun` is left. The file's view is checked in a small window (1000x650) and on a
full HD screen: every noise lane and every line of the bits legend must show in both.

Needs Debian's chromium (`.ci/run` installs it) and playwright (the `test` extra); no
`playwright install`. Rerun's page renders on WebGL2 through SwiftShader: the first frame with data
takes about 15 s on 2 cores, so the page is polled.
"""
from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator
from urllib.parse import urlsplit

import numpy as np
import pytest

import rerun.blueprint as rrb

from scc_net.record import rerun_convert as conv
from scc_net.record.recording import SAMPLES
from scc_net.record.rerun_server import free_port, port_free, rerun_executable

pytestmark = pytest.mark.xdist_group("browser")  # one chromium at a time

CHROMIUM = Path("/usr/bin/chromium")
SAMPLE = SAMPLES / "paper-multi-dpcm-b6.mcap"
PAPER = (("vehicle", "controlled"), ("autonomous", "autonomous"))  # the sample's planar objects
SMALL, LARGE = (1000, 650), (1920, 1080)  # window sizes: a small laptop's browser, a full HD screen
RENDER_TIMEOUT = 150.0  # breaks off as soon as the panels show data (about 15 s on an idle 2-core machine)
POLL_S = 0.3

if not CHROMIUM.exists():
    pytest.skip(f"{CHROMIUM} not found: apt-get install chromium (as .ci/run does)", allow_module_level=True)
playwright = pytest.importorskip("playwright.sync_api", reason="playwright missing: pip install -e '.[test]'")


def _near(a: np.ndarray, rgb: tuple[int, int, int], tol: int = 45) -> np.ndarray:
    return np.abs(a - np.array(rgb)).sum(axis=2) < tol


def _grey_text(a: np.ndarray) -> np.ndarray:
    """Pixels of dark grey text (labels, the legend); the plots' lines are coloured, not grey."""
    return (a.max(axis=2) - a.min(axis=2) < 25) & (a.sum(axis=2) < 450)


Rect = tuple[int, int, int, int]  # top, bottom, left, right


def _view_rects(node, rect: Rect, out: dict[str, Rect]) -> dict[str, Rect]:
    """Each view's rectangle (by origin), splitting rect along the blueprint's containers and shares,
    so the cut follows whatever layout `rerun_convert.blueprint` builds."""
    if isinstance(node, rrb.View):
        out[str(node.origin)] = rect
        return out
    across = isinstance(node, rrb.Horizontal)
    shares = np.array((node.column_shares if across else node.row_shares) or [1] * len(node.contents), dtype=float)
    top, bottom, left, right = rect
    lo, hi = (left, right) if across else (top, bottom)
    edges = (lo + (hi - lo) * np.concatenate([[0], np.cumsum(shares) / shares.sum()])).astype(int)
    for child, a, b in zip(node.contents, edges[:-1], edges[1:]):
        _view_rects(child, (top, bottom, int(a), int(b)) if across else (int(a), int(b), left, right), out)
    return out


def _panels(a: np.ndarray, S: int) -> dict[str, np.ndarray]:
    """The screenshot cut along the blueprint, between the top bar and the collapsed time panel: the
    plane; the bits, the noise strips and each time series below their title bars (and the middle of
    each band, away from its edges); the y labels of the series."""
    H, W = a.shape[:2]
    r = _view_rects(conv.blueprint(S, PAPER).root_container, (40, H - 35, 0, W), {})

    def middle(lo: int, hi: int) -> slice:
        return slice(int(lo + 0.2 * (hi - lo)), int(hi - 0.2 * (hi - lo)))

    (pt, pb, pl, pr), (bt, bb, bl, br), (nt, nb, nl, nr) = r["/"], r["/bits"], r["/noise"]
    out = {"plane": a[pt + 25:pb - 5, pl + 5:pr - 5], "bits": a[middle(bt, bb), bl + 40:br - 5],
           "noise": a[middle(nt, nb), nl:nr - 5],
           # below the title bar, above the x axis's labels
           "bits plot": a[bt + 25:bb - 25, bl:br], "noise lanes": a[nt + 25:nb, nl:nr - 5]}
    for name in ("queue", "cost", "error"):
        lo, hi, left, right = r["/" + name]
        out[name] = a[middle(lo, hi), left + 40:right]
        # the y axis's labels above "0": below the title bar, above the "0" label and the x axis
        out[name + " y labels"] = a[lo + 30:hi - 25, left + 2:left + 30]
    return out


def _runs(rows: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each run of True in a 1-d array."""
    d = np.diff(np.concatenate([[0], rows.astype(int), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _noise_lanes(noise: np.ndarray) -> int:
    """Noise strips drawn whole: bands of rows mostly in the good or the bad colour, at least 12 high."""
    strip = (_near(noise, conv.GOOD, 30) | _near(noise, conv.BAD, 30)).mean(axis=1) > 0.6
    return sum(1 for lo, hi in _runs(strip) if hi - lo >= 12)


def _text_lines(a: np.ndarray) -> list[tuple[int, int]]:
    """Rows of a that hold a line of grey text: runs of rows with some, gaps of up to 2 rows closed,
    6 to 16 rows high."""
    rows = _grey_text(a).any(axis=1)
    for lo, hi in _runs(~rows):
        if hi - lo <= 2 and lo > 0 and hi < len(rows):
            rows[lo:hi] = True
    return [(lo, hi) for lo, hi in _runs(rows) if 6 <= hi - lo <= 16]


def _legend_entries(bits: np.ndarray, S: int) -> int:
    """Lines of the bits legend that show, in order: grey text ("sensor k") with sensor k's colour
    dot on its left. The x axis's labels have no dot; a legend cut short has fewer lines."""
    n = 0
    for k, (lo, hi) in enumerate(_text_lines(bits[:, 45:130])[:S]):
        if _near(bits[lo:hi, 20:50], conv.SENSOR_COLORS[k]).sum() < 6:
            break
        n += 1
    return n


def _shows_data(png: bytes, S: int) -> dict[str, int]:
    """Pixel counts that say each panel has drawn its data."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    p = _panels(a, S)
    return {
        "controlled path": int(_near(p["plane"], conv.COLORS["controlled", "true"]).sum()),
        "autonomous path": int(_near(p["plane"], conv.COLORS["autonomous", "true"]).sum()),
        "cost line": int(_near(p["cost"], conv.CTL).sum()),
        "error line": int(_near(p["error"], conv.UNCTL).sum()),
        "noise strips": int((_near(p["noise"], conv.GOOD, 20) | _near(p["noise"], conv.BAD, 20)).sum()),
        "noise lanes": _noise_lanes(p["noise lanes"]),
        "bits legend": _legend_entries(p["bits plot"], S),
        # a plot too short for its axis keeps only its "0" label: count the text of the others
        "cost y labels": int((p["cost y labels"].sum(axis=2) < 350).sum()),
    }


def _needed(S: int) -> dict[str, int]:
    """What every panel must show: pixel counts, and every sensor's noise lane and legend line."""
    return {"controlled path": 300, "autonomous path": 300, "cost line": 60, "error line": 60, "noise strips": 3000,
            "noise lanes": S, "bits legend": S, "cost y labels": 15}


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


def _short(counts: dict[str, int], S: int) -> dict[str, tuple[int, int]]:
    """What falls short of `_needed`: (seen, needed) by check."""
    return {k: (counts.get(k, 0), n) for k, n in _needed(S).items() if counts.get(k, 0) < n}


def _await_render(page, S: int, errors: list[str]) -> tuple[dict[str, int], bytes]:
    """Screenshots until every panel shows what `_needed` asks (or RENDER_TIMEOUT, or a page error).
    A screenshot waits for the page's next frame, which is what takes the time: the pause between
    them is short."""
    t0, counts, shot = time.time(), {}, b""
    while time.time() - t0 < RENDER_TIMEOUT and not errors:
        shot = page.screenshot()
        counts = _shows_data(shot, S)
        if not _short(counts, S):
            break
        time.sleep(POLL_S)
    return counts, shot


@contextlib.contextmanager
def _chromium() -> Iterator:
    """Headless Chromium (started while the command under test starts: it takes a second or two)."""
    with playwright.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                     args=["--disable-gpu", "--enable-unsafe-swiftshader"])
        try:
            yield browser
        finally:
            browser.close()


def _check_in_browser(browser, url: str, S: int, sizes: list[tuple[int, int]]) -> dict[tuple[int, int], dict[str, int]]:
    """Open url at each window size in turn (one page, resized), poll until every panel shows its data;
    fail on page errors or a request off 127.0.0.1. Returns the pixel counts by size."""
    requests: list[str] = []
    errors: list[str] = []
    console: list[str] = []
    seen: dict[tuple[int, int], dict[str, int]] = {}
    page = browser.new_page(viewport={"width": sizes[0][0], "height": sizes[0][1]})
    try:
        page.on("request", lambda r: requests.append(r.url))
        page.on("pageerror", lambda e: errors.append(str(e)))
        # Rerun logs every shader compilation at type "debug": keep the rest, to show on a failure
        page.on("console", lambda m: m.type != "debug" and console.append(f"{m.type}: {m.text[:160]}"))
        page.goto(url + "&renderer=webgl")  # WebGPU on SwiftShader crashes the viewer
        for w, h in sizes:  # the small one first: a first render takes longer in a larger window
            page.set_viewport_size({"width": w, "height": h})
            seen[w, h], shot = _await_render(page, S, errors)
            if _short(seen[w, h], S):
                Path(os.environ.get("SCC_NET_SHOT", f"/tmp/scc-net-view-failed-{w}x{h}.png")).write_bytes(shot)
                break
    finally:
        page.close()
    assert not errors, errors
    for size, counts in seen.items():
        assert not _short(counts, S), (size, _short(counts, S), counts, console[-15:])
    assert len(seen) == len(sizes), (seen, errors)
    off = [u for u in requests if urlsplit(u).scheme in ("http", "https", "ws", "wss")
           and urlsplit(u).hostname != "127.0.0.1"]
    assert not off, off
    assert any(f":{urlsplit(url).port}/" in u for u in requests)
    return seen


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
        with _chromium() as browser:
            url = _url_from(proc, 60)
            assert url.startswith(f"http://127.0.0.1:{web}/") and f"%3A{grpc}%2F" in url
            _check_in_browser(browser, url, S=4, sizes=[SMALL, LARGE])
    finally:
        if proc.poll() is None:
            _stop(proc, grpc, web)
    assert proc.returncode == 0


def test_live_run_web_in_chromium(tmp_path):
    web, grpc = free_port(), free_port()
    proc = _start(["run", "--scenario", "paper-multi", "--budget", "6", "--slots", "30", "--out", str(tmp_path),
                   "--no-progress", "--rerun", "web", "--port", str(web), "--grpc-port", str(grpc)], tmp_path)
    try:
        with _chromium() as browser:
            url = _url_from(proc, 60, stderr=True)  # printed as the run starts: watch it live
            _check_in_browser(browser, url, S=4, sizes=[SMALL])
        assert _url_from(proc, 60) == url  # on stdout once the run is over and the view is served on
    finally:
        if proc.poll() is None:
            _stop(proc, grpc, web)
    assert proc.returncode == 0


def _state_lines(png: bytes, width_share: float) -> list[int]:
    """Pixels of each cart-pole state's true line (`conv.STATE_COLORS`) in the left column of the window."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    left = a[40:-35, : int(a.shape[1] * width_share)]
    return [int(_near(left, conv.STATE_COLORS[j]).sum()) for j in range(4)]


def test_view_web_of_a_non_planar_scene_in_chromium(tmp_path):
    """cartpole has no planar object: its left column is the cart's time series, and every state's line draws."""
    run = subprocess.run([sys.executable, "-m", "scc_net", "run", "--scenario", "cartpole", "--scheme", "uc",
                          "--slots", "60", "--out", str(tmp_path), "--record", str(tmp_path / "cp.mcap"),
                          "--no-progress", "--json"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    web, grpc = free_port(), free_port()
    proc = _start(["view", str(tmp_path / "cp.mcap"), "--web", "--port", str(web), "--grpc-port", str(grpc)], tmp_path)
    errors: list[str] = []
    try:
        with _chromium() as browser:
            url = _url_from(proc, 60)
            page = browser.new_page(viewport={"width": LARGE[0], "height": LARGE[1]})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url + "&renderer=webgl")
            share = conv.COLUMN_SHARES[0] / sum(conv.COLUMN_SHARES)
            t0, lines = time.time(), [0] * 4
            while time.time() - t0 < RENDER_TIMEOUT and not errors and min(lines) < 150:
                shot = page.screenshot()
                lines = _state_lines(shot, share)
                time.sleep(POLL_S)
            page.close()
    finally:
        if proc.poll() is None:
            _stop(proc, grpc, web)
    assert not errors, errors
    assert min(lines) >= 150, lines  # p, p_dot, theta, theta_dot: each one's line on screen
