"""`scc-net plot`: figures of a recorded run, including a truncated one."""
from __future__ import annotations

import argparse
import dataclasses
import shutil
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from scc_net.record import plots
from scc_net.record import recording

from .conftest import RECORDED_SLOTS

SLOTS = RECORDED_SLOTS


@pytest.fixture
def run_mcap(recorded_run) -> Path:
    """The session's recorded paper-multi run (tests/conftest.py)."""
    return Path(recorded_run["recording"])


def _check_pngs(paths: list[Path], where: Path) -> None:
    assert [p.name for p in paths] == list(plots.FILES)
    for p in paths:
        assert p.parent == where and p.is_file()
        assert p.stat().st_size > 20_000, p  # a real figure, not an empty canvas
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 500 and img.shape[1] > 800, (p, img.shape)
        assert img[..., :3].std() > 0.05, p  # something drawn


def _parse(*argv: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="scc-net")
    plots.add_plot_parser(ap.add_subparsers(dest="cmd"))
    return ap.parse_args(["plot", *argv])


def test_plot_recording_writes_three_pngs(run_mcap, tmp_path):
    rec = recording.read(run_mcap)
    assert rec.truncated is None and rec.complete_slots == SLOTS
    _check_pngs(plots.plot_recording(rec, tmp_path / "figs"), tmp_path / "figs")
    head, warn = plots._title(rec, "x")
    assert warn is None and rec.spec["run_id"] in head and "paper-multi" in head and "dpcm" in head


def test_truncated_recording_still_plots(run_mcap, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = run_mcap.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    rec = recording.read(cut)
    assert rec.truncated and 0 < rec.complete_slots < SLOTS
    _check_pngs(plots.plot_recording(rec, tmp_path), tmp_path)
    _, warn = plots._title(rec, "x")
    assert warn and "TRUNCATED" in warn and f"{rec.complete_slots} of {SLOTS} slots" in warn
    # nothing complete at all: still three figures, each saying so
    empty = dataclasses.replace(rec, records=[], complete_slots=0)
    paths = plots.plot_recording(empty, tmp_path / "empty")
    assert all(p.is_file() and p.stat().st_size > 10_000 for p in paths)


def test_cmd_plot_default_out_is_the_recordings_folder(run_mcap, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(run_mcap.parent, run_dir)
    assert plots.cmd_plot(_parse(str(run_dir / "run.mcap"))) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(run_dir / f) for f in plots.FILES]
    # a run folder works too, and --out goes elsewhere
    assert plots.cmd_plot(_parse(str(run_dir), "--out", str(tmp_path / "o"))) == 0
    assert capsys.readouterr().out.split() == [str(tmp_path / "o" / f) for f in plots.FILES]


def test_cmd_plot_errors_cleanly(tmp_path, capsys):
    assert plots.cmd_plot(_parse(str(tmp_path / "nope.mcap"))) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "scc-net: error:" in err and "no such file" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    assert plots.cmd_plot(_parse(str(junk))) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not an scc-net recording" in err
    assert not list(tmp_path.glob("*.png"))
