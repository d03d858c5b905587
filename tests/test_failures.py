"""Bad input is refused up front, in one line naming the key, flag, file or endpoint; nothing is left behind."""
from __future__ import annotations

import json
import math
import shutil
import socket
from pathlib import Path

import pytest

from scc_net.cli.output import emit
from scc_net.core import scenario

from .conftest import cli_error

ROOT = Path(__file__).parents[1]
SAMPLE = ROOT / "scc_net/samples/paper-multi-dpcm-b6.mcap"
QUICK = ["--slots", "3", "--no-progress"]


# ---------------------------------------------------------------- scenario values (item 8)

def _scenario(tmp_path: Path, old: str, new: str) -> str:
    text = scenario.preset_text("paper-single")
    assert old in text
    path = tmp_path / "s.toml"
    path.write_text(text.replace(old, new, 1))
    return str(path)


@pytest.mark.parametrize("old,new,key", [
    ("speed = 1.0 ", "x0 = [nan, 0.0, 0.0, 0.0] ", "objects[0].x0"),
    ("process_noise = 1.0", "process_noise = inf", "objects[0].process_noise"),
    ("c_seed = 0", "c_seed = -1", "sensors[0].c_seed"),
    ("c_seed = 0\nn_y = 20\nsees = [\"vehicle\", \"autonomous\"]", "C = [[1e300, 0, 0, 0, 0, 0, 0, 0]]", "sensors[0].C"),
    ("c_seed = 0\nn_y = 20\nsees = [\"vehicle\", \"autonomous\"]", "C = [[nan, 0, 0, 0, 0, 0, 0, 0]]", "sensors[0].C"),
])
def test_bad_scenario_values_name_their_key(capsys, tmp_path, old, new, key):
    path = _scenario(tmp_path, old, new)
    if "C = " in new:  # one row: n_z must fit
        Path(path).write_text(Path(path).read_text().replace("n_z = 3", "n_z = 1", 1))
    cli_error(capsys, ["sim", "--scenario", path, "--rate", "2", "--episodes", "1", *QUICK], key)


# ---------------------------------------------------------------- flags (item 8)

@pytest.mark.parametrize("cmd", ["sim", "run"])
@pytest.mark.parametrize("budget,policy", [("nan", None), ("inf", "greedy-l3"), ("-1", "greedy-l3"),
                                           ("-1", "ppo-l3"), ("nan", "ppo-l3")])
def test_bad_budget_is_refused_before_anything_runs(capsys, tmp_path, cmd, budget, policy):
    argv = [cmd, "--scenario", "paper-multi", "--budget", budget, *QUICK]
    argv += ["--policy", policy] if policy else []
    argv += ["--out", str(tmp_path)] if cmd == "run" else ["--episodes", "1"]
    cli_error(capsys, argv, "--budget", budget)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("fault", ["1=slow:abc", "1=slow:nan", "1=slow:-1", "1=slow:", "x=garbage", "9=garbage",
                                   "1=late:2", "1=late:-0.1", "1=garbage:1"])
def test_bad_fault_is_refused(capsys, tmp_path, fault):
    cli_error(capsys, ["run", "--budget", "4", "--fault", fault, "--out", str(tmp_path), *QUICK], "--fault", fault)
    assert not list(tmp_path.iterdir())


def test_json_output_is_always_json(capsys):
    emit({"lqr_cost": math.nan, "nested": {"v": [1.0, -math.inf]}, "ok": True}, True)
    out = capsys.readouterr().out

    def no_constants(name: str):
        raise AssertionError(f"bare {name} in --json output")

    assert json.loads(out, parse_constant=no_constants) == {"lqr_cost": None, "nested": {"v": [1.0, None]}, "ok": True}


# ---------------------------------------------------------------- checkpoints (item 9)

@pytest.mark.parametrize("damage", ["garbage", "empty", "truncated"])
def test_bad_checkpoint_is_one_line_naming_the_file(capsys, tmp_path, damage):
    good = ROOT / "scc_net/models/paper-single/gru-l3/s0.pt"
    bad = tmp_path / "paper-single/gru-l3/s0.pt"
    bad.parent.mkdir(parents=True)
    shutil.copy(good.with_suffix(".json"), bad.with_suffix(".json"))
    bad.write_bytes({"garbage": b"\x80\x04K\x01." + bytes(range(256)) * 4, "empty": b"",
                     "truncated": good.read_bytes()[: good.stat().st_size // 2]}[damage])
    line = cli_error(capsys, ["sim", "--scenario", "paper-single", "--scheme", "gru-l3", "--models", str(tmp_path),
                           "--rate", "2", "--episodes", "1", *QUICK], str(bad))
    assert "weights_only" not in line


def test_bad_agent_checkpoint_is_one_line_naming_the_file(capsys, tmp_path):
    bad = tmp_path / "paper-multi/ppo-l3/agent.pt"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    line = cli_error(capsys, ["sim", "--policy", "ppo-l3", "--scheme", "dpcm", "--budget", "4", "--models", str(tmp_path),
                           "--episodes", "1", *QUICK], str(bad))
    assert "weights_only" not in line


def test_nothing_loads_checkpoints_unsafely():
    """weights_only=False unpickles arbitrary objects: loading a file could run its code."""
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "scc_net").rglob("*.py")
                 if "weights_only=False" in p.read_text()]
    assert not offenders


# ---------------------------------------------------------------- endpoints (item 10)

@pytest.fixture
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_run_on_a_port_in_use_is_one_line_and_leaves_nothing(capsys, tmp_path, busy_port):
    ep = f"tcp/127.0.0.1:{busy_port}"
    cli_error(capsys, ["run", "--budget", "4", "--listen", ep, "--out", str(tmp_path), *QUICK], ep)
    assert not list(tmp_path.iterdir())


def test_replay_on_a_port_in_use_is_one_line(capsys, busy_port):
    ep = f"tcp/127.0.0.1:{busy_port}"
    cli_error(capsys, ["replay", str(SAMPLE), "--speed", "0", "--listen", ep], ep)


def test_a_malformed_endpoint_is_one_line(capsys, tmp_path):
    cli_error(capsys, ["run", "--budget", "4", "--listen", "nonsense", "--out", str(tmp_path), *QUICK], "nonsense")
    assert not list(tmp_path.iterdir())
