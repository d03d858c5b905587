"""Sweeps: one executor for every study, resumable, faults handled, nothing off loopback.

The sweep is a small `compare` (uc, dpcm and kgru-l3 at r = 1, 2 on paper-single, 4 episodes of 100 slots). Ray runs in one local instance per module (tests/ray_runner.py: scc-net's own start,
2 CPUs, no dashboard) inside a network namespace with only loopback up (`unshare -rn`); without Ray or
without a namespace its tests are skipped, saying which.
"""
from __future__ import annotations

import importlib.util
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from scc_net.codecs.models import DEFAULT_MODELS
from scc_net.study.executor import LocalPool, SweepFailed, loopback_namespace
from scc_net.study.compare import CompareConfig, compare
from scc_net.study.points import decode, encode

from .sweep_tasks import trigger

pytestmark = pytest.mark.xdist_group("sweep")  # one local Ray instance at a time

REPO = Path(__file__).resolve().parents[1]
SMALL = {"scenario": "paper-single", "schemes": ("dpcm", "kgru-l3"), "rates": (1, 2), "episodes": 4, "slots": 100}
POINTS = [("uc", 0), ("dpcm", 1), ("dpcm", 2), ("kgru-l3", 1), ("kgru-l3", 2)]
TRIGGERED = "tests.sweep_tasks:triggered"
HAS_RAY = importlib.util.find_spec("ray") is not None


def _records(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "points" / "compare").glob("*.json"))


def small_compare(out: Path, executor, progress: bool = False, resume: bool = False, fn=None, extra=None, **kw) -> dict:
    """The small compare (SMALL, with kw's changes) into out."""
    cfg = CompareConfig(out=out, **{**SMALL, **kw})
    return compare(cfg, executor, resume, progress, **({"fn": fn} if fn else {}), extra=extra)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> bytes:
    """The sweep on the local pool, uninterrupted: compare.json's bytes."""
    out = tmp_path_factory.mktemp("reference")
    small_compare(out, executor=LocalPool(2))
    return (out / "compare.json").read_bytes()


class Runner:
    def __init__(self, proc: subprocess.Popen, err: Path):
        self.proc, self.err, self.lines = proc, err, queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("@@ "):
                self.lines.put(json.loads(line[3:]))
        self.lines.put(None)

    def reply(self, timeout: float = 180) -> dict:
        try:
            r = self.lines.get(timeout=timeout)
        except queue.Empty:
            r = None
        assert r is not None, f"the Ray runner gave no answer; its stderr:\n{self.err.read_text()[-4000:]}"
        return r

    def call(self, req: dict, timeout: float = 180) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return self.reply(timeout)

    def compare(self, out: Path, **kw) -> dict:
        return self.call({"call": "compare", "kwargs": {"out": str(out), **SMALL, **kw}})


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}


@pytest.fixture(scope="module")
def ray_runner(tmp_path_factory):
    if not HAS_RAY:
        pytest.skip("ray is not installed (pip install -e '.[ray]')")
    argv = loopback_namespace([sys.executable, "-m", "tests.ray_runner"])
    if argv is None:
        pytest.skip("cannot make a network namespace with only loopback up here (unshare -rn): Ray is not started "
                    "outside one")
    err = tmp_path_factory.mktemp("ray") / "runner.err"
    proc = subprocess.Popen(argv, cwd=REPO, env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=err.open("w"), text=True)
    runner = Runner(proc, err)
    try:
        assert runner.reply().get("ready")
        assert "started a local Ray instance" in err.read_text()  # said on the terminal
        yield runner
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------- Ray gives the pool's bytes


def test_ray_gives_the_process_pool_s_json_byte_for_byte(reference, ray_runner, tmp_path):
    r = ray_runner.compare(tmp_path)
    assert r["ok"], r
    assert r["stats"]["tasks"] == len(POINTS) and r["stats"]["retried"] == 0
    assert (tmp_path / "compare.json").read_bytes() == reference
    assert len(_records(tmp_path)) == len(POINTS)  # every finished point on disk


def test_no_socket_the_sweep_opened_listens_off_loopback(ray_runner, tmp_path):
    assert ray_runner.compare(tmp_path, schemes=("dpcm",), rates=(1,), episodes=2, slots=20)["ok"]
    r = ray_runner.call({"call": "sockets"})
    assert r["sockets"], "Ray listens somewhere: the check must see it"
    assert r["off_loopback"] == [], r["sockets"]


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and `ip netns`")
def test_the_local_instance_stays_on_loopback_beside_an_outside_interface(tmp_path):
    """Beside an interface with an address and a default route (where Ray alone would advertise that address
    and bind every server on all interfaces), scc-net's local instance binds 127.0.0.1 only. The interface's
    other end is in a namespace of its own: nothing reaches a real network."""
    if not HAS_RAY:
        pytest.skip("ray is not installed (pip install -e '.[ray]')")
    tag = f"sccray{os.getpid() % 100000}"
    a, b = f"{tag}-a", f"{tag}-b"
    made = []
    try:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "add", ns], check=True, capture_output=True)
            made.append(ns)
        for cmd in (["link", "add", "r0", "netns", a, "type", "veth", "peer", "name", "r1", "netns", b],
                    ["-n", a, "addr", "add", "10.252.0.2/24", "dev", "r0"], ["-n", a, "link", "set", "lo", "up"],
                    ["-n", a, "link", "set", "r0", "up"], ["-n", b, "link", "set", "r1", "up"],
                    ["-n", a, "route", "add", "default", "via", "10.252.0.1"]):
            subprocess.run(["ip", *cmd], check=True, capture_output=True)
    except subprocess.CalledProcessError as e:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        pytest.skip(f"cannot make network namespaces here: {' '.join(e.cmd)}: {e.stderr.decode().strip()}")
    try:
        p = subprocess.run(["ip", "netns", "exec", a, sys.executable, "-m", "tests.ray_runner", "--check-sockets"],
                           cwd=REPO, env=_env(), capture_output=True, text=True, timeout=180)
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    line = next((x for x in p.stdout.splitlines() if x.startswith("@@ ")), None)
    assert line, p.stderr[-4000:]
    r = json.loads(line[3:])
    assert r["canary_seen"], "the check sees a socket bound to 0.0.0.0"
    assert r["sockets"] and r["off_loopback"] == [], r["sockets"]


# ---------------------------------------------------------------- faults


@pytest.mark.parametrize("where", ["pool", "ray"])
def test_a_worker_killed_mid_task_is_retried_and_the_sweep_completes(where, reference, request, tmp_path):
    triggers = tmp_path / "triggers"
    triggers.mkdir()
    trigger(triggers, "kill", ("kgru-l3", 1)).touch()  # its first try SIGKILLs its own worker
    out = tmp_path / "out"
    if where == "pool":
        ex = LocalPool(2)
        small_compare(out, executor=ex, progress=False, fn=_triggered(), extra={"triggers": str(triggers)})
        stats = ex.stats
    else:
        r = request.getfixturevalue("ray_runner").compare(out, fn=TRIGGERED, extra={"triggers": str(triggers)})
        assert r["ok"], r
        stats = r["stats"]
    assert not trigger(triggers, "kill", ("kgru-l3", 1)).exists()  # it did die once
    assert (stats["retried"], stats["failed"]) == (1, 1)
    assert (out / "compare.json").read_bytes() == reference  # the right numbers
    why = "killed by SIGKILL (killed, or out of memory)" if where == "pool" else "WorkerCrashedError"
    assert f"kgru-l3/1: worker died ({why}" in (out / "points" / "compare" / "sweep.log").read_text()


@pytest.mark.parametrize("where", ["pool", "ray"])
def test_a_deterministic_failure_names_its_point_and_keeps_the_finished_ones(where, reference, request, tmp_path):
    triggers = tmp_path / "triggers"
    triggers.mkdir()
    trigger(triggers, "fail", ("kgru-l3", 1)).touch()
    out = tmp_path / "out"
    extra = {"triggers": str(triggers)}
    if where == "pool":  # one worker: uc, dpcm/1 and dpcm/2 finish before kgru-l3/1 fails
        with pytest.raises(SweepFailed) as e:
            small_compare(out, executor=LocalPool(1), progress=False, fn=_triggered(), extra=extra)
        msg = str(e.value)
        assert len(_records(out)) == 3
    else:
        r = request.getfixturevalue("ray_runner").compare(out, fn=TRIGGERED, extra=extra)
        assert not r["ok"] and r["type"] == "SweepFailed", r
        msg = r["error"]
        assert all(not n.startswith("kgru-l3_1-") for n in _records(out))
    log = out / "points" / "compare" / "sweep.log"
    assert msg.startswith("kgru-l3/1 failed: ValueError: no codec for kgru-l3 at r = 1"), msg
    assert f"traceback in {log}" in msg and "finish with --resume" in msg
    assert "Traceback (most recent call last)" in log.read_text() and "triggered" in log.read_text()
    if where == "pool":  # the cause gone, --resume runs what is missing and gives the uninterrupted table
        ex = LocalPool(1)
        small_compare(out, executor=ex, progress=False, fn=_triggered(), extra=extra, resume=True)
        assert ex.stats["tasks"] == 2
        assert (out / "compare.json").read_bytes() == reference


# ---------------------------------------------------------------- resuming


@pytest.fixture
def ctrl_c_raises():
    """SIGINT raises KeyboardInterrupt here, as at a terminal: a suite started in the background by a
    non-interactive shell (`pytest &`) inherits it ignored."""
    prev = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, prev)


def test_an_interrupted_sweep_resumes_running_only_the_missing_points(reference, tmp_path, capfd, ctrl_c_raises):
    triggers = tmp_path / "triggers"
    triggers.mkdir()
    out, extra = tmp_path / "out", {"triggers": str(triggers)}
    # Ctrl-C while the fourth point runs, once the driver has kept the three before it (it gets each result
    # a moment after the worker sent it)
    trigger(triggers, "interrupt", ("kgru-l3", 1)).write_text(f"{out / 'points' / 'compare'}\n3")
    with pytest.raises(KeyboardInterrupt):
        small_compare(out, executor=LocalPool(1), progress=False, fn=_triggered(), extra=extra)
    err = capfd.readouterr().err
    assert f"stopped: 3 of 5 points finished, kept in {out / 'points' / 'compare'}; to finish the others:" in err
    assert err.rstrip().endswith("--resume"), err
    assert len(_records(out)) == 3 and not (out / "compare.json").exists()
    ex = LocalPool(1)
    small_compare(out, executor=ex, progress=False, fn=_triggered(), extra=extra, resume=True)
    assert ex.stats["tasks"] == 2  # only kgru-l3 at 1 and 2
    assert "--resume: 3 of 5 points already in" in capfd.readouterr().err
    assert (out / "compare.json").read_bytes() == reference
    ex = LocalPool(1)  # again: nothing left to run
    small_compare(out, executor=ex, progress=False, fn=_triggered(), extra=extra, resume=True)
    assert ex.stats["tasks"] == 0 and (out / "compare.json").read_bytes() == reference


def test_a_changed_model_invalidates_only_the_points_that_read_it(tmp_path, capfd):
    models = tmp_path / "models"
    shutil.copytree(DEFAULT_MODELS / "paper-single" / "kgru-l3", models / "paper-single" / "kgru-l3")
    out = tmp_path / "out"
    kw = {"rates": (1,), "models": models}
    first = small_compare(out, executor=LocalPool(1), progress=False, **kw)
    recs = {json.loads(p.read_text())["label"]: json.loads(p.read_text()) for p in (out / "points" / "compare").glob("*.json")}
    assert [d[1] for d in recs["kgru-l3/1"]["deps"]] == ["paper-single/kgru-l3/s0.pt"]  # what it read
    assert recs["uc/0"]["deps"] == recs["dpcm/1"]["deps"] == []
    shutil.copy(DEFAULT_MODELS / "paper-single" / "kgru-l2" / "s0.pt", models / "paper-single" / "kgru-l3" / "s0.pt")
    ex = LocalPool(1)
    second = small_compare(out, executor=ex, progress=False, resume=True, **kw)
    assert ex.stats["tasks"] == 1  # kgru-l3/1 alone
    assert "--resume: 2 of 3 points already in" in capfd.readouterr().err
    assert second["rows"][:2] == first["rows"][:2] and second["rows"][2] != first["rows"][2]


# ---------------------------------------------------------------- the pieces


def test_the_point_store_s_encoding_is_exact():
    import numpy as np

    x = {"a": (1, 2.5, None, True), "f32": np.arange(6, dtype=np.float32).reshape(2, 3) / 3, "n": float("nan"),
         "inf": [-float("inf"), 1e-310, 0.1 + 0.2], "s": np.float64(1 / 3), 3: "int key", "__t__": "tagged",
         "p": Path("a/b"), "i64": np.array([2**62], dtype=np.int64), "b": b"\x00\xff"}
    y = decode(json.loads(json.dumps(encode(x))))
    assert list(y) == list(x) and type(y["a"]) is tuple and y["a"] == x["a"]
    assert y["f32"].dtype == np.float32 and y["f32"].tobytes() == x["f32"].tobytes() and y["f32"].flags.writeable
    assert np.isnan(y["n"]) and y["inf"] == x["inf"] and type(y["s"]) is np.float64 and y["s"] == x["s"]
    assert y[3] == "int key" and y["__t__"] == "tagged" and y["p"] == Path("a/b") and y["i64"][0] == 2**62
    assert y["b"] == b"\x00\xff"
    with pytest.raises(TypeError, match="holds a object"):
        encode(object())


def test_without_ray_the_ray_flag_says_how_to_install_it_in_one_line(monkeypatch, capsys, tmp_path):
    from scc_net.cli.main import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if it were not installed
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    assert main(["reproduce", "compression", "--ray", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err == "scc-net: error: --ray: Ray is not installed: pip install 'scc-net[ray]' (or pip install ray==2.60.0)\n"
    assert not (tmp_path / "out").exists()


def _triggered():
    from .sweep_tasks import triggered

    return triggered


# ---------------------------------------------------------------- training chains


def test_a_training_chain_is_a_task_of_the_executor_and_is_not_run_again(tmp_path, monkeypatch):
    """`reproduce --retrain`'s chains go through the studies' executor; a step whose card holds exactly its
    command is skipped, so a stopped retraining continues where it was."""
    from scc_net.study import shipped

    cmd = ["train", "codec", "--scenario", "paper-single", "--sensor", "0", "--arch", "gru", "--level", "L1",
           "--steps", "2", "--batch", "8", "--slots", "30", "--heldout", "6", "--seed", "1"]
    monkeypatch.setattr(shipped, "chains", lambda which="all": [[cmd]])
    ex = LocalPool(1)
    shipped.run_chains(tmp_path, "all", ex, progress=False)
    assert ex.stats["tasks"] == 1
    card = tmp_path / "paper-single" / "gru-l1" / "s0.json"
    assert json.loads(card.read_text())["command"].startswith("scc-net " + " ".join(cmd) + " ")
    weights = (tmp_path / "paper-single" / "gru-l1" / "s0.pt").stat().st_mtime_ns
    shipped.run_chains(tmp_path, "all", LocalPool(1), progress=False)
    assert (tmp_path / "paper-single" / "gru-l1" / "s0.pt").stat().st_mtime_ns == weights


def test_ray_before_the_study_s_name_is_refused_naming_what_it_took(capsys):
    from scc_net.cli.main import main
    from scc_net.study.executor import ray_address

    with pytest.raises(SystemExit) as e:
        main(["reproduce", "--ray", "compression"])
    assert e.value.code == 2
    assert ("error: argument --ray: 'compression' is not a cluster address (auto, ray://host:port, host:port); for a "
            "local instance put --ray after the study's name, or write --ray=local") in capsys.readouterr().err
    assert [ray_address(a) for a in ("auto", "local", "ray://10.0.0.1:10001", "10.0.0.1:6379")] == [
        "auto", "local", "ray://10.0.0.1:10001", "10.0.0.1:6379"]
