"""`scc-net compare`: the table, CSV, JSON and figure of any scene, paired against uc, and its refusals."""
from __future__ import annotations

import csv
import json

import pytest

from scc_net.cli.main import main

from .conftest import cli_error


def test_compare_writes_the_table_paired_against_uc(capsys, tmp_path):
    out = tmp_path / "cmp"
    argv = ["compare", "--scenario", "cartpole", "--schemes", "dpcm", "--policies", "equal", "--budgets", "0.335,8",
            "--episodes", "3", "--slots", "120", "--out", str(out), "--no-progress", "--jobs", "1"]
    assert main(argv) == 0
    assert "| dpcm | equal | R = 0.335 |" in capsys.readouterr().out
    res = json.loads((out / "compare.json").read_text())
    assert res["min_rate_bits"] == pytest.approx(0.6702, abs=1e-4)
    uc, low, high = res["rows"]
    assert (uc["scheme"], uc["lqr_cost_excess"], uc["lqr_cost_excess_sem"]) == ("uc", 0.0, 0.0)
    assert low["budget"] == 0.335 and low["lost"] and low["episodes_lost"] == 3  # half the data-rate minimum
    assert low["lqr_cost_excess"] == pytest.approx(low["lqr_cost"] - uc["lqr_cost"], rel=1e-9)
    assert high["bits_per_slot"] == pytest.approx(8.0)
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert [r["scheme"] for r in rows] == ["uc", "dpcm", "dpcm"]
    assert (out / "compare.png").stat().st_size > 10_000
    assert "lost in 3 of 3" in (out / "compare.md").read_text()
    # Resumable: a second run with --resume takes every point from the store, to the same JSON.
    assert main(argv + ["--resume"]) == 0
    assert "3 of 3 points already" in capsys.readouterr().err
    assert json.loads((out / "compare.json").read_text()) == res


@pytest.mark.parametrize("extra,words", [
    (["--rates", "1,9"], ["--rates", "0..6"]),
    (["--budgets", "0,2"], ["--budgets", "positive"]),
    (["--budgets", "2", "--policies", "fixed"], ["--policies", "fixed"]),
    (["--episodes", "1"], ["--episodes", "at least 2"]),
    (["--policies", "equal"], ["--policies", "--budgets"]),
    (["--scenario", "nowhere.toml"], ["nowhere.toml"]),
])
def test_compare_refuses_bad_arguments_by_name(capsys, tmp_path, extra, words):
    cli_error(capsys, ["compare", "--out", str(tmp_path), "--no-progress", *extra], *words)


def test_sigterm_keeps_the_finished_points_and_says_how_to_resume(tmp_path):
    """kill (SIGTERM) as Ctrl-C: exit 130, the points finished so far kept, and the command that finishes them."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "cmp"
    proc = subprocess.Popen([sys.executable, "-m", "scc_net", "compare", "--scenario", "paper-single", "--schemes",
                             "dpcm", "--rates", "1,2,3,4,5,6", "--episodes", "2", "--slots", "300", "--jobs", "1",
                             "--out", str(out), "--no-progress"], stderr=subprocess.PIPE, text=True)
    store = out / "points" / "compare"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(store.glob("*.json"))) < 2 and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err
    kept = len(list(store.glob("*.json")))
    assert 2 <= kept < 7 and f"points finished, kept in {store}; to finish the others:" in err, err
    assert err.rstrip().splitlines()[-2].endswith("--resume") and "Traceback" not in err, err
    assert not (out / "compare.json").exists()
