"""Small faults a CLI user hits: each refused up front in one line naming its flag, key or file."""
from __future__ import annotations

import argparse
import asyncio
import errno
import io
import logging
import os
import sys
import warnings
from pathlib import Path

import pytest

from scc_net.cli import main as cli
from scc_net.emulator import launcher as emulator
from scc_net.record import recording
from scc_net.core import scenario
from scc_net.emulator import service
from scc_net.emulator import spawn
from scc_net.emulator.service import Context, RunSpec, ServiceError

from .conftest import FakeNode, cli_error

ROOT = Path(__file__).parents[1]
SAMPLE = ROOT / "scc_net/samples/paper-multi-dpcm-b6.mcap"


@pytest.fixture
def nothing_starts(monkeypatch, tmp_path):
    """`run` must refuse before the launcher starts a process: starting one fails the test at once."""
    def started(*a, **k):
        raise AssertionError("a run was started")

    monkeypatch.setattr(emulator, "run", started)
    monkeypatch.setattr(spawn, "warm", started)
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ---------------------------------------------------------------- flags

@pytest.mark.parametrize("cmd", ["run", "sim"])
@pytest.mark.parametrize("flags,words", [
    (["--seed", "-1"], ["--seed must be >= 0, got -1"]),
    (["--slots", "0"], ["--slots", "got 0"]),
    (["--slots", str(scenario.MAX_SLOTS + 1)], ["--slots", str(scenario.MAX_SLOTS + 1)]),
])
def test_run_and_sim_refuse_a_bad_flag_before_anything_starts(capsys, nothing_starts, cmd, flags, words):
    extra = ["--out", str(nothing_starts / "out")] if cmd == "run" else ["--episodes", "1"]
    cli_error(capsys, [cmd, *flags, "--no-progress", *extra], *words)
    assert not list(nothing_starts.iterdir())  # no run folder, no MCAP, no log


@pytest.mark.parametrize("flags,flag,value,other", [
    (["--time-scale", "0"], "--time-scale", "0.0", "--deadline"),
    (["--time-scale", "nan"], "--time-scale", "nan", "--deadline"),
    (["--deadline", "1.5"], "--deadline", "1.5", "--time-scale"),
    (["--deadline", "0"], "--deadline", "0.0", "--time-scale"),
    (["--sensors-per-process", "0"], "--sensors-per-process", "0", "--deadline"),
])
def test_time_scale_and_deadline_each_name_their_own_flag(capsys, nothing_starts, flags, flag, value, other):
    line = cli_error(capsys, ["run", *flags, "--out", str(nothing_starts), "--no-progress"], flag, f"got {value}")
    assert other not in line
    assert not list(nothing_starts.iterdir())


@pytest.mark.parametrize("flag", ["--episodes", "--batch"])
def test_sim_names_which_count_is_wrong(capsys, flag):
    line = cli_error(capsys, ["sim", flag, "0", "--slots", "3", "--no-progress"], flag, "got 0")
    assert not [other for other in ("--episodes", "--batch", "--slots") if other != flag and other in line]


def test_run_help_describes_the_star_and_no_help_says_peer_mode():
    ap = cli._parser()
    subs = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    run_help = " ".join(subs.choices["run"].format_help().split())
    assert "star" in run_help and "router" in run_help and "client" in run_help and "multicast" in run_help
    for name, p in subs.choices.items():
        assert "peer" not in p.format_help().lower(), name


# ---------------------------------------------------------------- recording paths

@pytest.mark.parametrize("argv", [["info"], ["replay"], ["replay", "--verify"]])
def test_a_directory_given_as_a_recording_is_called_a_directory(capsys, tmp_path, argv):
    line = cli_error(capsys, [*argv, str(tmp_path)], str(tmp_path), "is a directory")
    assert "no such file" not in line
    cli_error(capsys, [*argv, str(tmp_path / "none.mcap")], "no such file")


# ---------------------------------------------------------------- scenario files

def _doc(n_sensors: int = 1, **sensor) -> dict:
    s = {"c_seed": 0, "n_y": 20, "n_z": 1, **sensor}
    return {"sensors": [s] * n_sensors, "noise": {"model": "markov", "good": 1.0, "bad": 30.0}}


@pytest.mark.parametrize("doc,key,value", [
    (_doc(n_y=100000), "sensors[0].n_y", 100000),
    (_doc(n_y=scenario.MAX_N_Y + 1), "sensors[0].n_y", scenario.MAX_N_Y + 1),
    ({**_doc(), "sensors": [{"C": [[0.1] * 8] * (scenario.MAX_N_Y + 1), "n_z": 1}]}, "sensors[0].C",
     scenario.MAX_N_Y + 1),
    (_doc(n_sensors=scenario.MAX_SENSORS + 1), "sensors", scenario.MAX_SENSORS + 1),
    ({**_doc(), "slots": 10**9}, "slots", 10**9),
    (_doc(link={"delay": scenario.MAX_DELAY + 1}), "sensors[0].link.delay", scenario.MAX_DELAY + 1),
    ({**_doc(), "noise": {"model": "schedule", "good": 1.0, "bad": 30.0, "segments": [
        {"slots": scenario.MAX_SLOTS, "states": ["good"]}, {"slots": 1, "states": ["bad"]}]}},
     "noise.segments[1].slots", scenario.MAX_SLOTS + 1),
])
def test_scenario_sizes_have_an_upper_limit_named_by_key(doc, key, value):
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(doc)
    msg = str(e.value)
    assert msg.startswith(f"{key}: expected at most ") and f"got {value}" in msg and "memory" in msg, msg


def test_the_size_limits_keep_the_presets_and_the_largest_tested_scenario():
    for name in scenario.PRESETS:
        scenario.load(name)
    scenario.parse(_doc(n_sensors=64))  # test_speed's 64 sensors
    scenario.parse({**_doc(), "slots": 100000})  # the Ctrl-C tests' run length
    scenario.parse(_doc(n_y=scenario.MAX_N_Y, link={"delay": scenario.MAX_DELAY}))


def test_a_scenario_size_error_reaches_the_user_in_one_line(capsys, tmp_path):
    f = tmp_path / "big.toml"
    f.write_text(scenario.preset_text("paper-single").replace("n_y = 20", "n_y = 100000"))
    cli_error(capsys, ["sim", "--scenario", str(f), "--episodes", "1", "--no-progress"], "sensors[0].n_y", "100000")


def test_a_scenario_file_that_is_not_utf8_is_named(capsys, tmp_path):
    f = tmp_path / "latin1.toml"
    f.write_bytes(scenario.preset_text("paper-single").replace("paper-single", "caf\xe9").encode("latin-1"))
    cli_error(capsys, ["scenario", "show", str(f)], str(f), "not UTF-8")


# ---------------------------------------------------------------- the recorder on a full disk

class _FullDisk(io.FileIO):
    """A file on a disk with `room` bytes left: writes what fits, then ENOSPC."""

    def __init__(self, path, room: int):
        super().__init__(path, "wb")
        self.room = room

    def write(self, b) -> int:
        if not self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = super().write(bytes(b)[:self.room])
        self.room -= n
        return n


def _recorder_on_full_disk(monkeypatch, path: Path, room: int):
    """The recorder's body for the shipped sample's run, writing to `path` with `room` bytes left."""
    from services import recorder

    rec = recording.read(SAMPLE)

    def full_disk_open(p, mode="r", *a, **k):  # only `path` is on the full disk: nothing else is written
        return io.BufferedWriter(_FullDisk(p, room)) if Path(p) == path and mode == "wb" else open(p, mode, *a, **k)

    monkeypatch.setattr(recording, "open", full_disk_open, raising=False)  # the module's, before the builtin
    spec = RunSpec(**{**rec.spec, "record": str(path)})
    node = FakeNode()
    body = recorder.setup(Context(spec, spec.scn(), node, logging.getLogger("recorder"), None))
    return [(f"scc/{spec.run_id}/{r.topic}", r.raw) for r in rec], body, node


def test_a_full_disk_stops_the_recorder_in_one_line_naming_the_file(monkeypatch, tmp_path):
    path = tmp_path / "run.mcap"
    msgs, body, node = _recorder_on_full_disk(monkeypatch, path, 60_000)

    async def go():
        task = asyncio.ensure_future(body())
        for key, data in msgs:
            node.queues["**"].put_nowait((key, data, 0.0, 0.0))
        return (await asyncio.gather(task, return_exceptions=True))[0]

    err = asyncio.run(go())
    assert isinstance(err, ServiceError) and str(err) == f"cannot write {path}: No space left on device", err
    partial = recording.read(path)  # what reached the disk reads back, up to its last whole slot
    assert partial.truncated and 0 < partial.complete_slots < recording.read(SAMPLE).complete_slots


def test_a_full_disk_before_the_first_slot_is_one_line_too(monkeypatch, tmp_path):
    with pytest.raises(ServiceError, match=f"cannot write {tmp_path / 'run.mcap'}: No space left on device"):
        _recorder_on_full_disk(monkeypatch, tmp_path / "run.mcap", 100)


def test_serve_exits_with_a_service_error_as_its_one_line(monkeypatch, tmp_path):
    async def full(*a, **k):
        raise ServiceError("cannot write /r/run.mcap: No space left on device")

    monkeypatch.setattr(sys, "argv", ["recorder", "--spec", "s.json", "--credentials", "c.json"])
    monkeypatch.setattr(RunSpec, "load", staticmethod(lambda p: RunSpec(**{**recording.read(SAMPLE).spec})))
    monkeypatch.setattr(service, "load", lambda *a: None)
    monkeypatch.setattr(service, "_main", full)
    monkeypatch.setattr(service.torch, "set_num_threads", lambda n: None)
    monkeypatch.setattr(logging, "basicConfig", lambda **k: None)
    with pytest.raises(SystemExit) as e:
        service.serve("recorder", lambda ctx: None)
    assert e.value.code == "recorder: cannot write /r/run.mcap: No space left on device"


# ---------------------------------------------------------------- services forked by the zygote

def test_a_preloaded_service_runs_as_main_without_a_warning(monkeypatch, capsys):
    """The zygote imports services.X before it forks; run as `__main__` it must not start its log with runpy's
    RuntimeWarning that it found services.X in sys.modules (the launcher showed that as a dead service's
    last lines)."""
    import services.plant  # as the zygote's PRELOAD does

    monkeypatch.setitem(sys.modules, "services.plant", services.plant)  # back after the test, for the others
    monkeypatch.setattr(sys, "argv", ["services.plant", "--help"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert spawn.run_main("services.plant") == 0
    assert "--spec" in capsys.readouterr().out


def test_a_forked_service_that_exits_with_a_message_prints_it(monkeypatch, capsys, tmp_path):
    """sys.exit("why") prints the why in a fresh interpreter; forked by the zygote it must too."""
    (tmp_path / "says_why.py").write_text('import sys\nif __name__ == "__main__":\n    sys.exit("says_why: no")\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "argv", ["says_why"])
    assert spawn.run_main("says_why") == 1
    assert capsys.readouterr().err.strip() == "says_why: no"
    sys.modules.pop("says_why", None)

