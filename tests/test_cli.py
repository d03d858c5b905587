"""The `scc-net` command line."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from scc_net.codecs import registry
from scc_net.core import scenario
from scc_net.cli.main import main

torch.set_num_threads(1)

KEYS = ("lqr_cost", "lqr_cost_sem", "est_mse", "rec_mse", "bits_per_slot", "bits_per_sensor",
        "codewords_sha256", "episodes", "slots", "seed")
RATE = {"paper-single": ["--rate", "2"], "paper-multi": ["--budget", "4"], "cartpole": ["--rate", "2"], "cartpole-one-sensor": ["--rate", "4"], "crossing": ["--budget", "12"]}
BITS = {"paper-single": 6.0, "paper-multi": 4.0, "cartpole": 4.0, "cartpole-one-sensor": 4.0, "crossing": 12.0}  # what RATE spends a slot


def _sim(capsys, *extra, preset="paper-single", scheme="dpcm", slots="20", episodes="2"):
    argv = ["sim", "--scenario", preset, "--scheme", scheme, "--slots", slots, "--episodes", episodes,
            "--json", "--no-progress", *extra]
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 0, err
    return json.loads(out)


@pytest.mark.parametrize("preset", scenario.PRESETS)
@pytest.mark.parametrize("scheme", registry.CLASSICAL)
def test_sim_every_scheme_json(capsys, preset, scheme):
    m = _sim(capsys, *RATE[preset], preset=preset, scheme=scheme)
    for k in KEYS:
        assert k in m, k
    S = scenario.load(preset).S
    assert isinstance(m["bits_per_sensor"], list) and len(m["bits_per_sensor"]) == S
    assert (m["episodes"], m["slots"], m["seed"]) == (2, 20, 0)
    assert len(m["codewords_sha256"]) == 64 and int(m["codewords_sha256"], 16) >= 0
    assert m["lqr_cost"] > 0 and m["lqr_cost_sem"] >= 0 and m["est_mse"] > 0
    assert m["bits_per_slot"] == pytest.approx(sum(m["bits_per_sensor"]))
    if scheme in ("uc", "no-control"):
        n_y = sum(s.n_y for s in scenario.load(preset).sensors)
        assert m["bits_per_slot"] == 64 * n_y and m["rec_mse"] == 0.0
    elif scheme == "none":
        assert m["bits_per_slot"] == 0
    else:
        assert m["bits_per_slot"] == pytest.approx(BITS[preset])


def test_sim_seed_changes_result(capsys):
    a = _sim(capsys, "--seed", "1")
    b = _sim(capsys, "--seed", "1")
    c = _sim(capsys, "--seed", "2")
    assert a == b
    assert a["codewords_sha256"] != c["codewords_sha256"] and c["seed"] == 2


@pytest.mark.parametrize("scheme", ["dpcm", "uc"])
def test_sim_batch_size_does_not_change_codewords(capsys, scheme):
    """`--batch` only groups episodes: same seed, same codewords (sim help text).

    Fails for uc: its codewords are raw float64 y, and batched matmuls differ
    from one-row ones in the last bit (see the report)."""
    a = _sim(capsys, "--batch", "1", scheme=scheme, episodes="3")
    b = _sim(capsys, scheme=scheme, episodes="3")
    assert a["lqr_cost"] == pytest.approx(b["lqr_cost"], rel=1e-12)
    assert a["codewords_sha256"] == b["codewords_sha256"]


def test_sim_table_output(capsys):
    rc = main(["sim", "--scheme", "none", "--slots", "5", "--episodes", "2", "--no-progress"])
    out, _ = capsys.readouterr()
    assert rc == 0
    assert any(line.startswith("lqr_cost ") for line in out.splitlines())
    assert "codewords_sha256" in out


def _expect_error(capsys, argv, *words):
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("scc-net: error:")
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_cli_unknown_scenario(capsys):
    _expect_error(capsys, ["sim", "--scenario", "no-such-thing", "--no-progress"], "no-such-thing")


def test_cli_rate_out_of_range(capsys):
    _expect_error(capsys, ["sim", "--rate", "9", "--slots", "5", "--episodes", "1", "--no-progress"], "rate", "9")


def test_cli_bad_toml(capsys, tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("slots = [\n")
    _expect_error(capsys, ["sim", "--scenario", str(f), "--no-progress"], "not valid TOML")


def test_cli_bad_scenario_key(capsys, tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(scenario.preset_text("paper-single").replace("n_z = 3", "n_z = 30"))
    _expect_error(capsys, ["sim", "--scenario", str(f), "--no-progress"], "sensors[0].n_z")


def test_cli_bad_budget(capsys):
    _expect_error(capsys, ["sim", "--scenario", "paper-multi", "--budget", "100", "--slots", "5", "--no-progress"],
                  "budget")


def test_cli_zero_slots_is_rejected(capsys):
    """`--slots 0` must be an error (run_sim checks slots < 1), not silently the scenario's 500 slots."""
    _expect_error(capsys, ["sim", "--scheme", "none", "--slots", "0", "--episodes", "1", "--no-progress"], "--slots")


def test_cli_negative_episodes(capsys):
    _expect_error(capsys, ["sim", "--slots", "5", "--episodes", "-1", "--no-progress"], "--episodes")


def test_scenario_show_roundtrip(capsys, tmp_path):
    assert main(["scenario", "show", "paper-multi"]) == 0
    out, _ = capsys.readouterr()
    f = tmp_path / "multi.toml"
    f.write_text(out)
    assert scenario.load(f) == scenario.load("paper-multi")
    # show of a file works too, and a bad name is an error
    assert main(["scenario", "show", str(f)]) == 0
    assert capsys.readouterr().out == out
    _expect_error(capsys, ["scenario", "show", "nope"], "nope")


def test_scenario_list(capsys):
    assert main(["scenario", "list"]) == 0
    assert capsys.readouterr().out.split() == list(scenario.PRESETS)


def test_module_help():
    p = subprocess.run([sys.executable, "-m", "scc_net", "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "sim" in p.stdout and "scenario" in p.stdout
