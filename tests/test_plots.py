"""`scc-net plot`: figures of a recorded run, including a truncated one."""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import tomllib
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

import scc_net.core
from scc_net.core import layout
from scc_net.cli import plot as cli_plot
from scc_net.record import plots
from scc_net.record import recording

from .conftest import RECORDED_SLOTS

SLOTS = RECORDED_SLOTS


@pytest.fixture
def run_mcap(recorded_run) -> Path:
    """The session's recorded paper-multi run (tests/conftest.py)."""
    return Path(recorded_run["recording"])


class Synthetic(recording.Recording):
    """A recording whose series are given, not read: plots and the Rerun conversion of any scene
    without running it."""

    def __init__(self, spec: dict, d: dict[str, np.ndarray]):
        super().__init__(Path("synthetic.mcap"), spec, {}, [], None, len(d["x"]))
        self.d = d

    def series(self) -> dict[str, np.ndarray]:
        return self.d


def synthetic_run(preset: str, T: int = 30) -> Synthetic:
    """A recording of T slots of a preset's scene: random-walk states, estimates off by a little, the
    desired path the free motion, random grants, noise states and admitted bits."""
    doc = tomllib.loads((Path(scc_net.core.__file__).parent / "presets" / f"{preset}.toml").read_text())
    n, S = sum(p.n for p in layout.parts(doc)), len(doc["sensors"])
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(scale=0.3, size=(T, n)), axis=0)
    r = rng.integers(0, 3, size=(T, S))
    n_z = np.array([s["n_z"] for s in doc["sensors"]])
    d = {"x": x, "x_hat": x + rng.normal(scale=0.05, size=(T, n)), "x_des": x + 0.5, "u": np.zeros((T, 1)),
         "cost": rng.random(T), "Sigma": np.broadcast_to(0.01 * np.eye(n), (T, n, n)).copy(),
         "bad": rng.random((T, S)) < 0.3, "r": r, "V": rng.normal(size=T),
         "bits_admitted": (r * n_z).astype(float), "bits_offered": (r * n_z).astype(float)}
    spec = {"run_id": f"synthetic-{preset}", "scheme": "dpcm", "budget": 6.0, "seed": 0, "slots": T, "scenario": doc}
    return Synthetic(spec, d)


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
    cli_plot.add_plot_parser(ap.add_subparsers(dest="cmd"))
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
    assert cli_plot.cmd_plot(_parse(str(run_dir / "run.mcap"))) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(run_dir / f) for f in plots.FILES]
    # a run folder works too, and --out goes elsewhere
    assert cli_plot.cmd_plot(_parse(str(run_dir), "--out", str(tmp_path / "o"))) == 0
    assert capsys.readouterr().out.split() == [str(tmp_path / "o" / f) for f in plots.FILES]


def test_cmd_plot_errors_cleanly(tmp_path, capsys):
    assert cli_plot.cmd_plot(_parse(str(tmp_path / "nope.mcap"))) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "scc-net: error:" in err and "no such file" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    assert cli_plot.cmd_plot(_parse(str(junk))) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not an scc-net recording" in err
    assert not list(tmp_path.glob("*.png"))


@pytest.fixture
def figures(monkeypatch) -> dict:
    """The figures `plot_recording` draws, by file name (kept after they are saved and closed)."""
    out, save = {}, plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: out.setdefault(path.name, fig) and save(fig, path))
    return out


def _texts(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes for t in [*ax.texts, ax.title, ax._left_title, ax._right_title,
                                                      *(ax.get_legend().get_texts() if ax.get_legend() else [])]]


def _error_line(fig, n_x: int) -> np.ndarray:
    """The estimation error as drawn in cost.png, checking its label divides by n_x."""
    ax = fig.axes[1]
    line = next(ln for ln in ax.get_lines() if ln.get_label().startswith("‖x − x̂‖²/"))
    assert line.get_label().startswith(f"‖x − x̂‖²/{n_x} ")
    assert any(ln.get_label().startswith(f"tr Σ / {n_x} ") for ln in ax.get_lines())
    return line.get_ydata()


def test_cartpole_plots_its_states_over_time(tmp_path, figures):
    rec = synthetic_run("cartpole")
    d = rec.series()
    _check_pngs(plots.plot_recording(rec, tmp_path), tmp_path)
    traj = figures["trajectories.png"]
    assert len(traj.axes) == 1 and traj.axes[0].get_xlabel().startswith("slot")  # no plane: nothing is planar
    lines = traj.axes[0].get_lines()
    assert len(lines) == 8 and [ln.get_linestyle() for ln in lines[:2]] == ["-", "--"]  # true, estimate
    np.testing.assert_array_equal(lines[4].get_ydata(), d["x"][:, 2])  # theta
    assert {"p", "p_dot", "theta", "theta_dot"} <= set(_texts(traj))
    assert any(t.startswith("cart (controlled, cartpole)") for t in _texts(traj))
    np.testing.assert_allclose(_error_line(figures["cost.png"], 4), ((d["x"] - d["x_hat"]) ** 2).sum(1) / 4)


def test_crossing_plots_every_object_in_the_plane(tmp_path, figures):
    rec = synthetic_run("crossing")
    d = rec.series()
    _check_pngs(plots.plot_recording(rec, tmp_path), tmp_path)
    traj = figures["trajectories.png"]
    names = [p.name for p in layout.parts(rec.spec["scenario"])]
    assert len(traj.axes) == 1 and traj.axes[0].get_xlabel() == "p_x [m]"
    assert set(names) <= set(_texts(traj))  # each path labelled with its object's name
    legend = [t for t in _texts(traj) if t.startswith(("controlled:", "autonomous:", "passive:"))]
    assert legend == ["controlled: car1, car2, car3", "autonomous: bus", "passive: walker1, walker2, walker3, ..."]
    # 7 objects draw true, estimate and desired, the 6 walkers (passive: no reference) no desired; 2 markers each
    assert len(traj.axes[0].get_lines()) == 4 * 5 + 6 * 4
    walker3 = np.array([ln.get_xydata() for ln in traj.axes[0].get_lines() if ln.get_color() == plots.PASSIVE
                        and ln.get_linestyle() == "-"][2])
    np.testing.assert_array_equal(walker3, d["x"][:, 20:22])
    np.testing.assert_allclose(_error_line(figures["cost.png"], 28), ((d["x"] - d["x_hat"]) ** 2).sum(1) / 28)
    assert "sensor 0  (n_z = 2, sees car1, car2, walker1, walker2)" in _texts(figures["bits.png"])


def test_sees_names_the_objects():
    paper = layout.parts({})  # the flat keys: the paper's two vehicles
    assert [plots._sees(w, paper) for w in ("both", "ctl", "unctl")] == ["vehicle, autonomous", "vehicle", "autonomous"]
    assert plots._sees(["car1", "walker2"], paper) == "car1, walker2"
