"""Shared fixtures: one recorded emulation serves the recording, plot and viewer tests. A run spawns 8 + S
processes, most of its time is start-up, so the suite makes it once (per worker).

The suite runs on pytest-xdist (`-n auto`, at least 4 workers: pyproject.toml). Tests whose outcome depends
on time kept, realtime emulations above all, are marked `realtime`: they run one after another on one worker
(the `xdist_group` "realtime") and each alone, while no other test runs: a realtime test holds a lock file
exclusively, every other test holds it shared. Measured on 2 cores: a realtime run beside three CPU-bound
tests, even at a lower priority (nice 10), misses tens of deadlines and works off a stall's backlog slowly.
"""
from __future__ import annotations

import asyncio
import contextlib
import fcntl
import io
import json
import os
import re
import sys
import tempfile
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from scc_net.cli.main import main

RECORDED_SLOTS = 40


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "realtime: the outcome depends on time kept; runs alone (tests/conftest.py)")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items) -> None:
    """Every realtime test in one xdist group (before xdist reads the groups)."""
    for item in items:
        if item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.xdist_group("realtime"))


def pytest_xdist_auto_num_workers(config) -> int:
    """`-n auto`: 4 workers at least: the emulations and the browser tests spend much of their time waiting."""
    return max(4, os.cpu_count() or 1)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """A realtime test runs alone: it takes the run's lock file exclusively, any other test shared (setup,
    the test and teardown: a module's realtime runs are made in its first test's setup)."""
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if run is None:  # -n 0: one test at a time anyway
        yield
        return
    with open(Path(tempfile.gettempdir()) / f"scc-net-tests-{run}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX if item.get_closest_marker("realtime") else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def recorded_run(tmp_path_factory) -> dict:
    """paper-multi, dpcm, budget 6 (r time-shares between 1 and 2), 40 lockstep slots, recorded."""
    out = tmp_path_factory.mktemp("recorded")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["run", "--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "6",
                   "--slots", str(RECORDED_SLOTS), "--out", str(out), "--json", "--no-progress"])
    assert rc == 0
    return json.loads(buf.getvalue())


EXTENDING = Path(__file__).parents[1] / "docs" / "extending.md"


def doc_module(tmp_path: Path, monkeypatch, tag: str, module: str) -> None:
    """docs/extending.md's `<!-- tag -->` python block as an importable `module` in tmp_path (also for
    subprocesses)."""
    code = re.search(rf"<!-- {tag} -->\n```python\n(.*?)```\n<!-- /{tag} -->", EXTENDING.read_text(), re.S)
    assert code, f"docs/extending.md lost its {tag} example"
    (tmp_path / f"{module}.py").write_text(code.group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    sys.modules.pop(module, None)


class FakeNode:
    """Just enough of `transport.Node` for a service's body or an `Inbox`: a queue per subscribed suffix,
    puts recorded."""

    def __init__(self, name: str = "link") -> None:
        self.name = name  # the service it stands in for: its reader asks again under that service's tree
        self.queues: dict[str, asyncio.Queue] = {}
        self.sent: list[tuple[str, bytes]] = []

    def inbox(self, suffix: str) -> asyncio.Queue:
        return self.queues.setdefault(suffix, asyncio.Queue())

    def put(self, suffix: str, data: bytes) -> None:
        self.sent.append((suffix, data))


@contextlib.contextmanager
def copy_recording(src: Path, dst: Path, metadata: dict[str, dict] | None = None):
    """A copy of a recording's schemas, channels and metadata (records named in `metadata` replaced) in dst;
    yields (messages, write): the source's (channel, message) pairs in file order, and
    write(channel_id, message, data=None) to pass one on, with other bytes if given. The copy is finished
    on leaving."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        summary = reader.get_summary()
        sids = {sid: w.register_schema(x.name, x.encoding, x.data) for sid, x in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id])
                for cid, c in summary.channels.items()}
        for m in reader.iter_metadata():
            w.add_metadata(m.name, (metadata or {}).get(m.name, m.metadata))

        def write(channel_id: int, msg, data: bytes | None = None) -> None:
            w.add_message(cids[channel_id], msg.log_time, msg.data if data is None else data, msg.publish_time)

        yield ((ch, msg) for _, ch, msg in reader.iter_messages(log_time_order=False)), write
        w.finish()


def run_processes(run_id: str) -> dict[int, str]:
    """Live processes of a run, pid -> what names it: its command line or, for a service forked by the
    zygote (`scc_net.emulator.spawn`, whose command line it keeps), an open file in the run's folder (its log)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            names = [(d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")]
            names += [os.readlink(f) for f in (d / "fd").iterdir()]
        except OSError:
            continue
        hit = next((n for n in names if run_id in n), None)
        if hit is not None:
            out[int(d.name)] = hit
    return out


def kill_run(proc, run_id: str | None) -> None:
    """SIGKILL a launcher (its process group) and every process of its run still alive, no clean shutdown: a
    test that fails before its run ends must not leave a 100 000-slot run loading the machine for the tests
    after it. The services are listed first and the launcher goes first: seeing one killed, it would stop the
    rest cleanly."""
    import signal
    services = run_processes(run_id) if run_id else {}
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    for pid in services:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def cli_json(capsys, *argv: str) -> dict:
    """`scc-net <argv> --json --no-progress`, which must succeed, as its JSON."""
    assert main(list(argv) + ["--json", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


def cli_error(capsys, argv: list[str], *words: str) -> str:
    """`scc-net <argv>`, which must fail with exit 2 and one line `scc-net: error: ...` holding every word."""
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("scc-net: error:"), err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]
