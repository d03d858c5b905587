"""Rerun views: MCAP -> .rrd (`rerun_convert`, read back with Rerun's own reader), the live stream
(`rerun_live`), the served viewer (`rerun_server`) and `scc-net view` (`scc_net.cli.view`)."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from scc_net.cli import main as cli
from scc_net.record import recording
from scc_net.record import rerun_server
from scc_net.cli import view as viewer
from scc_net.cli.main import main as cli_main
from scc_net.record import rerun_convert as conv
from scc_net.record.rerun_live import LiveView

from .conftest import RECORDED_SLOTS
from .test_plots import synthetic_run

SLOTS = RECORDED_SLOTS
SAMPLE = recording.SAMPLES / "paper-multi-dpcm-b6.mcap"
S = 4  # paper-multi


@pytest.fixture
def run_mcap(recorded_run) -> Path:
    """The session's recorded paper-multi run (tests/conftest.py)."""
    return Path(recorded_run["recording"])


def _read(rrd: Path) -> tuple[dict[str, int], dict[str, list], set[str], list]:
    """Rows per temporal entity, (slot, value) per temporal column, static entities, stores."""
    reader = RrdReader(str(rrd))
    rows: dict[str, int] = {}
    cols: dict[str, list] = {}
    static: set[str] = set()
    for ch in reader.stream().to_chunks():
        if ch.is_static:
            static.add(ch.entity_path)
            continue
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
        b = ch.to_record_batch()
        for name in b.schema.names:
            if ":" in name:
                cols.setdefault(f"{ch.entity_path}#{name}", []).extend(
                    zip(b.column("slot").to_pylist(), b.column(name).to_pylist()))
    return rows, {k: sorted(v, key=lambda a: a[0]) for k, v in cols.items()}, static, reader.recordings()


def _plane_range(rrd: Path) -> tuple[list[float], list[float]] | None:
    """x and y ranges of the plane view in the file's last blueprint that sets them."""
    reader, found = RrdReader(str(rrd)), None
    for bp in reader.blueprints():
        for ch in reader.stream(store=bp).to_chunks():
            b = ch.to_record_batch()
            if "VisualBounds2D:range" in b.schema.names:
                r = b.column("VisualBounds2D:range").to_pylist()[-1][0]
                found = r["x_range"], r["y_range"]
    return found


def _framed(rrd: Path, s: dict, parts) -> None:
    """Every position of the planar objects lies inside the plane view, off its edges (y is flipped)."""
    (x0, x1), (y0, y1) = _plane_range(rrd)
    pts = np.concatenate([conv.positions(s[key], parts, k) for key, k in conv.PIECES])
    pad = 0.03 * max(x1 - x0, y1 - y0)
    assert x0 + pad < pts[:, 0].min() and pts[:, 0].max() < x1 - pad
    assert y0 + pad < -pts[:, 1].max() and -pts[:, 1].min() < y1 - pad


def _entities() -> list[str]:
    paths = [f"/plane/{v}/{k}" for v in ("vehicle", "autonomous") for k in (*conv.KINDS, "now")]
    paths += [f"/bits/{w}/{s}" for w in ("granted", "admitted") for s in range(S)]
    paths += ["/queue/V", "/cost/lqr", "/error/est"] + [f"/noise/{s}" for s in range(S)]
    return paths


def test_convert_has_every_entity_with_a_row_per_slot(run_mcap, tmp_path):
    rec = recording.read(run_mcap)
    assert rec.truncated is None and rec.complete_slots == SLOTS
    rrd = conv.to_rerun(rec, tmp_path / "run.rrd")
    rows, cols, static, stores = _read(rrd)
    assert [(s.application_id, s.recording_id) for s in stores] == [("scc-net", rec.spec["run_id"])]
    for path in _entities():
        assert rows.get(path) == SLOTS, (path, rows.get(path))
    assert {"/plane", "/plane/vehicle/true", "/bits/granted/0", "/noise/0"} <= static  # flip and styles
    # both timelines, time = slot x dt
    b = next(ch for ch in RrdReader(str(rrd)).stream().to_chunks() if ch.entity_path == "/queue/V"
             and not ch.is_static).to_record_batch()
    slot, t = np.array(b.column("slot").to_pylist()), b.column("time").cast("int64").to_numpy()
    np.testing.assert_array_equal(t, slot * 100_000_000)  # dt = 0.1 s in ns

    # values are the recording's
    s = rec.series()
    est = np.array([v[0] for _, v in cols["/error/est#Scalars:scalars"]])
    np.testing.assert_allclose(est, ((s["x"] - s["x_hat"]) ** 2).sum(axis=1) / 8)
    for k in range(S):
        granted = np.array([v[0] for _, v in cols[f"/bits/granted/{k}#Scalars:scalars"]])
        admitted = np.array([v[0] for _, v in cols[f"/bits/admitted/{k}#Scalars:scalars"]])
        np.testing.assert_array_equal(granted, s["r"][:, k] * 1)  # n_z = 1
        np.testing.assert_array_equal(admitted, s["bits_admitted"][:, k])
        states = [v[0] for _, v in cols[f"/noise/{k}#StateChange:state"]]
        assert states == ["bad" if b else "good" for b in s["bad"][:, k]]
    assert set(np.unique(s["r"])) == {1, 2}  # time-sharing shows up in the bits
    strips = cols["/plane/vehicle/true#LineStrips2D:strips"]
    ends = np.array([st[0][1] for _, st in strips])
    np.testing.assert_allclose(ends, s["x"][:, 0:2], rtol=1e-6, atol=1e-6)  # float32 in Rerun
    starts = np.array([st[0][0] for _, st in strips])
    np.testing.assert_allclose(starts[1:], ends[:-1])  # one continuous trail
    heads = cols["/plane/autonomous/now#Points2D:positions"]
    np.testing.assert_allclose(np.array(heads[-1][1][0]), s["x"][-1, 4:6], rtol=1e-6, atol=1e-6)
    run = conv.RunInfo.from_spec(rec.spec)
    _framed(rrd, s, run.parts)  # no path cut at the panel's edge
    views = _views(conv.layout_of(rrd))
    assert views == _views(conv.blueprint(run.S, run.planar, run.series))
    assert views[0] == ("Spatial2DView", "/", "controlled blue, autonomous red; estimate light, desired dark")


def test_truncated_recording_converts_what_was_readable(run_mcap, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = run_mcap.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    rc = cli_main(["view", str(cut), "--no-open"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "truncated" in err
    rec = recording.read(cut)
    assert 0 < rec.complete_slots < SLOTS
    rows, _, _, _ = _read(cut.with_suffix(".rrd"))
    for path in _entities():
        assert rows.get(path) == rec.complete_slots, path


def test_missing_or_corrupt_file_is_a_clear_error(tmp_path, capsys):
    assert cli_main(["view", str(tmp_path / "nope.mcap"), "--no-open"]) == 2
    assert "no such file" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file" * 10)
    assert cli_main(["view", str(junk), "--no-open"]) == 2
    assert "not an scc-net recording" in capsys.readouterr().err
    assert not junk.with_suffix(".rrd").exists()


def test_live_stream_equals_conversion(run_mcap, tmp_path):
    """Feeding the recorded wire messages to LiveView gives the same entities and values as to_rerun."""
    rec = recording.read(run_mcap)
    bulk = conv.to_rerun(rec, tmp_path / "bulk.rrd")
    live = tmp_path / "live.rrd"
    view = LiveView(rec.spec, mode="save", save=live, flush_s=0.0)  # every slot its own send
    for r in rec.records:
        view.on_message(f"scc/{rec.spec['run_id']}/{r.topic}", r.raw)
    view.close()
    rows_b, cols_b, _, _ = _read(bulk)
    rows_l, cols_l, _, stores = _read(live)
    assert rows_l == rows_b
    assert cols_l.keys() == cols_b.keys()
    for k in cols_b:
        assert cols_l[k] == cols_b[k], k
    assert stores[0].recording_id == rec.spec["run_id"]
    assert _plane_range(bulk) is not None
    _framed(live, rec.series(), conv.RunInfo.from_spec(rec.spec).parts)  # once the run is over, the live view frames every path too


def test_granted_bits_per_scheme():
    spec = {"run_id": "x", "scheme": "dpcm", "scenario": {"dt": 0.1, "sensors": [
        {"n_z": 2, "n_y": 20, "c_seed": 1}, {"n_z": 1, "C": [[0.0] * 8] * 3}]}}
    r = np.array([[3, 1], [0, 2]])
    np.testing.assert_array_equal(conv.RunInfo.from_spec(spec).granted_bits(r), [[6, 1], [0, 2]])
    uc = conv.RunInfo.from_spec({**spec, "scheme": "uc"})
    np.testing.assert_array_equal(uc.granted_bits(r), [[1280, 192], [1280, 192]])
    np.testing.assert_array_equal(conv.RunInfo.from_spec({**spec, "scheme": "none"}).granted_bits(r), 0)


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    return [int(c) for t in Path(f"/proc/{pid}/task").iterdir() for c in (t / "children").read_text().split()]


def test_web_server_on_loopback_offline_idle_and_without_a_browser(run_mcap, tmp_path, monkeypatch):
    """The served page is patched and fenced by a CSP; a served file costs (almost) no CPU; rerun opens no
    browser; two servers with default ports run side by side; nothing listens off loopback."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # where Rerun would keep analytics state
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "home" / ".config"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "home" / ".local" / "share"))
    rrd = conv.to_rerun(run_mcap, tmp_path / "run.rrd")
    with rerun_server.WebServer() as srv, rerun_server.WebServer() as other:
        assert len({srv.web_port, srv.grpc_port, other.web_port, other.grpc_port}) == 4
        srv.push(rrd, conv.layout_of(rrd))
        with urllib.request.urlopen(srv.url, timeout=10) as r:
            page, csp = r.read(), r.headers["Content-Security-Policy"]
        assert b"re_viewer" in page and b"fonts.googleapis.com" not in page and b"fonts.gstatic.com" not in page
        assert f"connect-src 'self' http://127.0.0.1:{srv.grpc_port} " in csp and "default-src 'self'" in csp
        assert "hide_welcome_screen" in srv.url
        time.sleep(2.0)  # past the file's import
        pid = srv.proc.pid
        t0 = _cpu_s(pid)
        time.sleep(3.0)
        idle = _cpu_s(pid) - t0
        assert idle < 0.3, f"rerun used {idle:.2f} CPU s in 3 s serving a file with no browser connected"
        assert _children(pid) == [], "rerun started a child (a browser?)"
        ip = socket.gethostbyname(socket.gethostname())
        for port in (srv.web_port, srv.grpc_port):  # nothing listens on other interfaces
            if ip.startswith("127."):
                break
            with socket.socket() as s:
                s.settimeout(0.5)
                assert s.connect_ex((ip, port)) != 0
    assert srv.proc is None and rerun_server.port_free(srv.web_port) and rerun_server.port_free(srv.grpc_port)
    assert not list((tmp_path / "home").rglob("analytics*"))


def test_patch_index_strips_external_fonts():
    html = (b'<head><link rel="preconnect" href="https://fonts.googleapis.com" />\n<link\n  href="https://fonts.'
            b'googleapis.com/css2?family=Inter" rel="stylesheet" /><link rel="icon" href="favicon.svg"></head>')
    assert rerun_server.patch_index(html) == b'<head>\n<link rel="icon" href="favicon.svg"></head>'


def _view(args: list[str], tmp_path: Path) -> subprocess.Popen:
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "scc_net", "view", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def _served(proc: subprocess.Popen) -> int:
    """Wait for the printed URL; returns rerun's pid (the serving command's only child)."""
    line = proc.stdout.readline()
    assert line.startswith("http://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() is not None else "")
    kids = _children(proc.pid)
    assert len(kids) == 1, kids
    return kids[0]


def _gone(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.time() + timeout
    while True:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return True  # exited, not reaped yet
        except FileNotFoundError:
            return True
        if time.time() > deadline:
            return False
        time.sleep(0.1)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_view_web_stops_its_server_on_sigterm_and_sighup(sig, tmp_path):
    proc = _view([str(SAMPLE), "--web"], tmp_path)
    try:
        rerun_pid = _served(proc)
        proc.send_signal(sig)
        assert proc.wait(15) == 0, proc.stderr.read()  # unwound and stopped the server, not killed
        assert _gone(rerun_pid)
    finally:
        proc.kill()


def test_server_dies_with_a_killed_parent(tmp_path):
    """Even SIGKILL, which no handler sees, leaves no rerun behind (the kernel's parent-death signal)."""
    proc = _view([str(SAMPLE), "--web"], tmp_path)
    rerun_pid = None
    try:
        rerun_pid = _served(proc)
        proc.kill()
        proc.wait(5)
        assert _gone(rerun_pid), "rerun outlived its killed parent"
    finally:
        proc.kill()
        if rerun_pid is not None and not _gone(rerun_pid, 0):
            os.kill(rerun_pid, signal.SIGKILL)  # an orphan would hold its ports and a core


def test_taken_port_fails_before_the_conversion(tmp_path, capsys):
    mcap = tmp_path / "run.mcap"
    shutil.copy(SAMPLE, mcap)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert cli_main(["view", str(mcap), "--web", "--grpc-port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"--grpc-port {port}: 127.0.0.1:{port} is in use" in err and err.count("\n") == 1
    assert not mcap.with_suffix(".rrd").exists()  # nothing converted


def test_run_view_flags_need_rerun_web(capsys):
    assert cli.main(["run", "--slots", "3", "--port", "9999"]) == 2
    assert "--port: only with --rerun web" in capsys.readouterr().err
    assert cli.main(["run", "--slots", "3", "--rerun", "web", "--grpc-port", "70000"]) == 2
    assert "--grpc-port 70000: expected a port in 0..65535" in capsys.readouterr().err


def test_shipped_sample_outputs_go_to_the_cache(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    before = sorted(recording.SAMPLES.iterdir())
    assert cli_main(["view", str(SAMPLE), "--no-open"]) == 0
    assert cli.main(["plot", str(SAMPLE)]) == 0
    assert sorted(recording.SAMPLES.iterdir()) == before
    out = tmp_path / "scc-net" / "samples" / SAMPLE.stem
    assert {p.name for p in out.iterdir()} == {SAMPLE.stem + ".rrd", "trajectories.png", "bits.png", "cost.png"}
    assert recording.output_dir(tmp_path / "mine" / "run.mcap") == tmp_path / "mine"  # a user's run: beside it


def test_colours_are_the_plots_and_equal_grants_stay_visible():
    from matplotlib.colors import to_rgb

    from scc_net.record import plots

    rgb = lambda c: tuple(round(255 * v) for v in to_rgb(c))  # noqa: E731
    assert conv.CTL == rgb(plots.CTL) and conv.UNCTL == rgb(plots.UNCTL) and conv.BAD == rgb(plots.BAD)
    assert conv.COLORS["controlled", "true"] == conv.CTL and conv.COLORS["autonomous", "true"] == conv.UNCTL
    assert conv.PASSIVE == rgb(plots.PASSIVE) == conv.COLORS["passive", "true"]
    widths = [conv.bits_width(s, 4) for s in range(4)]
    assert widths == sorted(widths, reverse=True) and len(set(widths)) == 4  # nested, none hidden


def test_plane_bounds_frame_every_path():
    pts = np.array([[-3.0, 1.0], [5.0, 2.0], [0.0, -7.0]])
    (x0, x1), (y0, y1) = conv.plane_bounds(pts)
    assert x0 < -3 and x1 > 5 and y0 < -2 and y1 > 7  # the view's y is flipped
    assert conv.plane_bounds(np.empty((0, 2))) is None


def test_a_browser_opens_only_with_open(monkeypatch, capsys):
    opened: list[str] = []
    monkeypatch.setattr(viewer.webbrowser, "open", opened.append)
    server = SimpleNamespace(url="http://127.0.0.1:1/?url=x")
    viewer.announce(server, "scc-net view", open_browser=False)
    assert opened == [] and capsys.readouterr().out == server.url + "\n"  # the URL, for the user to open
    viewer.announce(server, "scc-net view", open_browser=True)
    assert opened == [server.url]


def _views(bp) -> list[tuple[str, str, str]]:
    """(kind, origin, name) of every view of a blueprint, in layout order."""
    def walk(node):
        if isinstance(node, rrb.View):
            return [(type(node).__name__, str(node.origin), str(node.name))]
        return [v for child in node.contents for v in walk(child)]
    return walk(bp.root_container)


def test_cartpole_converts_to_time_series_of_its_states(tmp_path):
    rec = synthetic_run("cartpole")
    s, run = rec.series(), conv.RunInfo.from_spec(rec.spec)
    assert run.n_x == 4 and run.planar == () and run.series == ("cart",)
    rrd = conv.to_rerun(rec, tmp_path / "cartpole.rrd")
    rows, cols, static, _ = _read(rrd)
    assert not any(p.startswith("/plane") for p in [*rows, *static])  # nothing planar
    for j, name in enumerate(("p", "p_dot", "theta", "theta_dot")):
        for kind, key in (("true", "x"), ("estimate", "x_hat")):
            path = f"/states/cart/{name}/{kind}"
            assert rows[path] == len(s["x"]) and path in static, path
            np.testing.assert_allclose([v[0] for _, v in cols[f"{path}#Scalars:scalars"]], s[key][:, j])
    est = np.array([v[0] for _, v in cols["/error/est#Scalars:scalars"]])
    np.testing.assert_allclose(est, ((s["x"] - s["x_hat"]) ** 2).sum(axis=1) / 4)  # over n_x = 4
    views = _views(conv.layout_of(rrd))
    assert views == _views(conv.blueprint(run.S, run.planar, run.series))  # the file's entities say the same
    assert views[0] == ("TimeSeriesView", "/states/cart", "cart: states, estimate light")
    assert not any(kind == "Spatial2DView" for kind, _, _ in views)


def test_crossing_draws_all_ten_objects_in_the_plane(tmp_path, monkeypatch):
    rec = synthetic_run("crossing")
    s, run = rec.series(), conv.RunInfo.from_spec(rec.spec)
    assert len(run.planar) == 10 and run.series == () and run.n_x == 28
    rrd = conv.to_rerun(rec, tmp_path / "crossing.rrd")
    rows, cols, _, _ = _read(rrd)
    T = len(s["x"])
    for name, role in run.planar:
        kinds = ("true", "estimate", "now") + (() if role == "passive" else ("desired",))
        for k in kinds:
            assert rows.get(f"/plane/{name}/{k}") == T, (name, k)
        assert (f"/plane/{name}/desired" in rows) == (role != "passive")  # a walker has no reference
    assert not any(p.startswith("/states") for p in rows)
    ends = np.array([st[0][1] for _, st in cols["/plane/walker3/true#LineStrips2D:strips"]])
    np.testing.assert_allclose(ends, s["x"][:, 20:22], rtol=1e-6, atol=1e-6)  # walker3: states 20, 21
    est = np.array([v[0] for _, v in cols["/error/est#Scalars:scalars"]])
    np.testing.assert_allclose(est, ((s["x"] - s["x_hat"]) ** 2).sum(axis=1) / 28)
    views = _views(conv.layout_of(rrd))
    assert views == _views(conv.blueprint(run.S, run.planar, run.series))
    assert views[0] == ("Spatial2DView", "/", "controlled blue, autonomous red, passive green; "
                                              "estimate light, desired dark")
    _framed(rrd, s, run.parts)
    assert _layout_args(rrd, monkeypatch) == (6, list(run.planar), [])  # in the scene's order, with roles


def test_live_stream_of_a_cartpole_equals_its_conversion(tmp_path):
    """LiveView on a scene without planar objects: the same entities and values as to_rerun."""
    rec = synthetic_run("cartpole", T=12)
    s = rec.series()
    bulk = conv.to_rerun(rec, tmp_path / "bulk.rrd")
    view = LiveView(rec.spec, mode="save", save=tmp_path / "live.rrd", flush_s=0.0)
    for t in range(len(s["x"])):
        truth = SimpleNamespace(x=s["x"][t], x_des=s["x_des"][t], cost=s["cost"][t])
        view.log_slot(t, truth, s["x_hat"][t], s["r"][t], s["bits_admitted"][t], s["V"][t], s["bad"][t])
    view.close()
    rows_b, cols_b, _, _ = _read(bulk)
    rows_l, cols_l, _, _ = _read(tmp_path / "live.rrd")
    assert rows_l == rows_b and cols_l.keys() == cols_b.keys()
    for k in cols_b:
        assert cols_l[k] == cols_b[k], k
    assert _views(conv.layout_of(tmp_path / "live.rrd")) == _views(conv.layout_of(bulk))


def _layout_args(rrd: Path, monkeypatch) -> tuple:
    """The sensors, planar (name, role) and time-series objects `layout_of` finds in a file."""
    seen = []
    monkeypatch.setattr(conv, "blueprint", lambda S, planar, series, bounds: seen.append((S, planar, series)))
    conv.layout_of(rrd)
    return seen[0]


def test_names_that_need_escaping_round_trip(tmp_path, monkeypatch):
    """An object's name may hold spaces and dots: its entities and the rebuilt layout still find it."""
    rec = synthetic_run("crossing", T=5)
    objects = rec.spec["scenario"]["objects"]
    objects[4] = {**objects[4], "name": "walker 1.a"}
    run = conv.RunInfo.from_spec(rec.spec)
    rrd = conv.to_rerun(rec, tmp_path / "escaped.rrd")
    rows, _, _, _ = _read(rrd)
    assert rows[f"/plane/{conv.esc('walker 1.a')}/true"] == 5
    assert _views(conv.layout_of(rrd)) == _views(conv.blueprint(run.S, run.planar, run.series))
    assert _layout_args(rrd, monkeypatch) == (run.S, list(run.planar), list(run.series))
