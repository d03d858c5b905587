"""Rerun views (`scc_net.viewer`): MCAP -> .rrd, read back with Rerun's own reader; the live stream."""
from __future__ import annotations

import socket
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from scc_net import recording, viewer

from .conftest import RECORDED_SLOTS

SLOTS = RECORDED_SLOTS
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


def _entities() -> list[str]:
    paths = [f"/plane/{v}/{k}" for v in viewer.VEHICLES for k in (*viewer.KINDS, "now")]
    paths += [f"/bits/{w}/{s}" for w in ("granted", "admitted") for s in range(S)]
    paths += ["/queue/V", "/cost/lqr", "/error/est"] + [f"/noise/{s}" for s in range(S)]
    return paths


def test_convert_has_every_entity_with_a_row_per_slot(run_mcap, tmp_path):
    rec = recording.read(run_mcap)
    assert rec.truncated is None and rec.complete_slots == SLOTS
    rrd = viewer.to_rerun(rec, tmp_path / "run.rrd")
    rows, cols, static, stores = _read(rrd)
    assert [(s.application_id, s.recording_id) for s in stores] == [("scc-net", rec.spec["run_id"])]
    for path in _entities():
        assert rows.get(path) == SLOTS, (path, rows.get(path))
    assert {"/plane", "/plane/ctl/true", "/bits/granted/0", "/noise/0"} <= static  # flip and styles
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
    strips = cols["/plane/ctl/true#LineStrips2D:strips"]
    ends = np.array([st[0][1] for _, st in strips])
    np.testing.assert_allclose(ends, s["x"][:, 0:2], rtol=1e-6, atol=1e-6)  # float32 in Rerun
    starts = np.array([st[0][0] for _, st in strips])
    np.testing.assert_allclose(starts[1:], ends[:-1])  # one continuous trail
    heads = cols["/plane/unctl/now#Points2D:positions"]
    np.testing.assert_allclose(np.array(heads[-1][1][0]), s["x"][-1, 4:6], rtol=1e-6, atol=1e-6)


def test_truncated_recording_converts_what_was_readable(run_mcap, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = run_mcap.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    rc = viewer.main([str(cut), "--no-open"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "truncated" in err
    rec = recording.read(cut)
    assert 0 < rec.complete_slots < SLOTS
    rows, _, _, _ = _read(cut.with_suffix(".rrd"))
    for path in _entities():
        assert rows.get(path) == rec.complete_slots, path


def test_missing_or_corrupt_file_is_a_clear_error(tmp_path, capsys):
    assert viewer.main([str(tmp_path / "nope.mcap"), "--no-open"]) == 2
    assert "no such file" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file" * 10)
    assert viewer.main([str(junk), "--no-open"]) == 2
    assert "not an scc-net recording" in capsys.readouterr().err
    assert not junk.with_suffix(".rrd").exists()


def test_live_stream_equals_conversion(run_mcap, tmp_path):
    """Feeding the recorded wire messages to LiveView gives the same entities and values as to_rerun."""
    rec = recording.read(run_mcap)
    bulk = viewer.to_rerun(rec, tmp_path / "bulk.rrd")
    live = tmp_path / "live.rrd"
    view = viewer.LiveView(rec.spec, mode="save", save=live, flush_s=0.0)  # every slot its own send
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


def test_granted_bits_per_scheme():
    spec = {"run_id": "x", "scheme": "dpcm", "scenario": {"dt": 0.1, "sensors": [
        {"n_z": 2, "n_y": 20, "c_seed": 1}, {"n_z": 1, "C": [[0.0] * 8] * 3}]}}
    r = np.array([[3, 1], [0, 2]])
    np.testing.assert_array_equal(viewer.RunInfo.from_spec(spec).granted_bits(r), [[6, 1], [0, 2]])
    uc = viewer.RunInfo.from_spec({**spec, "scheme": "uc"})
    np.testing.assert_array_equal(uc.granted_bits(r), [[1280, 192], [1280, 192]])
    np.testing.assert_array_equal(viewer.RunInfo.from_spec({**spec, "scheme": "none"}).granted_bits(r), 0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_web_viewer_serves_on_loopback_without_analytics(run_mcap, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # where Rerun would keep analytics state
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "home" / ".config"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "home" / ".local" / "share"))
    rrd = viewer.to_rerun(run_mcap, tmp_path / "run.rrd")
    web, grpc = _free_port(), _free_port()
    proc = viewer.serve_web(rrd, web, grpc)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200 and b"rerun" in r.read().lower()
        for port in (web, grpc):  # nothing listens on other interfaces
            with socket.socket() as s:
                s.settimeout(0.5)
                ip = socket.gethostbyname(socket.gethostname())
                if ip.startswith("127."):
                    continue
                assert s.connect_ex((ip, port)) != 0
    finally:
        viewer.stop(proc)
    assert proc.poll() is not None
    assert not list((tmp_path / "home").rglob("analytics*"))
