"""The run's lifecycle under faults: no orphans, no stalls, no misjudged codewords.

The multi-process tests start `scc-net run` as a process of its own, find each service's pid in its
log's `ready (pid N)` line, and signal the launcher or one service as a user (or the kernel) would.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Iterator

import pytest

from scc_net.emulator import launcher as emulator
from scc_net.emulator import wire
from scc_net.cli.main import main
from scc_net.record.recording import MAGIC
from scc_net.core.scenario import dumps, load
from scc_net.emulator.messages import Sizes
from scc_net.emulator.service import Context, RunSpec
from services import link

from .conftest import FakeNode

pytestmark = pytest.mark.realtime

SINGLE = ["--scenario", "paper-single", "--scheme", "dpcm", "--rate", "2"]  # 7 services
N_SERVICES = 7


class Launcher:
    """`scc-net run` in its own process; `pids` maps each service to its pid once all are ready."""

    def __init__(self, out: Path, *args: str):
        self.out = out
        self.proc = subprocess.Popen([sys.executable, "-m", "scc_net", "run", *SINGLE, "--out", str(out),
                                      "--no-progress", "--json", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.pids: dict[str, int] = {}

    def wait_ready(self, timeout: float = 120.0) -> dict[str, int]:
        deadline = time.time() + timeout
        while time.time() < deadline and self.proc.poll() is None:
            logs = {p.stem: p.read_text() for p in self.out.glob("*/logs/*.log")}
            found = {k: re.search(r"ready \(pid (\d+)\)", v) for k, v in logs.items()}
            if len(found) == N_SERVICES and all(found.values()):
                self.pids = {k: int(m.group(1)) for k, m in found.items()}
                return self.pids
            time.sleep(0.1)
        raise AssertionError(f"services never became ready: {self.proc.poll()}")

    def result(self, timeout: float) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, err

    @property
    def recording(self) -> Path:
        return next(self.out.glob("*/run.mcap"))


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] not in ("Z", "X")
    except OSError:
        return False


def _wait_gone(pids, timeout: float) -> float:
    """Seconds until every pid has exited (fails after `timeout`)."""
    t0 = time.time()
    while any(_alive(p) for p in pids):
        assert time.time() - t0 < timeout, f"still running after {timeout} s: {[p for p in pids if _alive(p)]}"
        time.sleep(0.05)
    return time.time() - t0


@contextlib.contextmanager
def launcher(out: Path, *args: str) -> Iterator[Launcher]:
    """A launcher that is gone afterwards, with its services, whatever the test did to it."""
    la = Launcher(out, *args)
    try:
        yield la
    finally:
        for pid in la.pids.values():  # a service left stopped would ignore the launcher's SIGTERM
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        if la.proc.poll() is None:
            la.proc.send_signal(signal.SIGINT)
            try:
                la.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                la.proc.kill()
        for pid in la.pids.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _assert_recording_closed(capsys, path: Path) -> None:
    """The MCAP has its footer: `info` and `verify` read it to the end, with no truncation warning."""
    assert path.read_bytes().endswith(MAGIC)
    capsys.readouterr()
    assert main(["info", str(path), "--json"]) == 0
    info, err = capsys.readouterr()
    assert "warning" not in err and json.loads(info)["slots_complete"] > 0, err
    assert main(["replay", str(path), "--verify", "--json"]) == 0
    verify, err = capsys.readouterr()
    assert "warning" not in err and json.loads(verify)["ok"], (verify, err)


# ---------------------------------------------------------------- item 1: the launcher killed or terminated

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_shut_the_run_down_like_ctrl_c(capsys, tmp_path, sig):
    with launcher(tmp_path, "--slots", "100000") as la:
        pids = la.wait_ready()
        time.sleep(1.0)
        la.proc.send_signal(sig)  # to the launcher alone, as `kill PID` or a closed terminal does
        rc, _, err = la.result(timeout=60)  # a few seconds; more on a loaded 2-core box
        assert rc == 130, err
        _wait_gone(pids.values(), 5.0)
    _assert_recording_closed(capsys, la.recording)


def test_services_exit_on_their_own_when_the_launcher_is_killed(capsys, tmp_path):
    with launcher(tmp_path, "--slots", "100000") as la:
        pids = la.wait_ready()
        time.sleep(1.0)
        la.proc.kill()  # SIGKILL: no stop is ever sent; the launcher's liveliness token goes
        la.proc.wait()
        gone = _wait_gone(pids.values(), 10.0)  # measured: 4.2 s (the 4 s grace, then shutdown)
    print(f"services exited {gone:.2f} s after the launcher's kill -9")
    _assert_recording_closed(capsys, la.recording)


# ---------------------------------------------------------------- item 2: quiet or departed services

def test_a_sensor_and_controller_stopped_for_5_s_resume_and_the_run_completes(tmp_path):
    """Realtime, 100 ms slots: both are SIGSTOPped for 5 s (their Zenoh sessions lapse and are rebuilt);
    what they missed counts as silent, then both take the current slot again."""
    slots, stop_s = 130, 5.0
    with launcher(tmp_path, "--slots", str(slots), "--mode", "realtime") as la:
        pids = la.wait_ready()
        time.sleep(1.5)
        for name in ("sensor-0", "controller"):
            os.kill(pids[name], signal.SIGSTOP)
        time.sleep(stop_s)
        for name in ("sensor-0", "controller"):
            os.kill(pids[name], signal.SIGCONT)
        rc, out, err = la.result(timeout=60)
    assert rc == 0, err
    m = json.loads(out)
    missed = stop_s / 0.1
    shim = m["shim"][0]
    assert 0.8 * missed <= shim["deadline_misses"] <= missed + 40, shim  # slack for a loaded box
    assert 0.8 * missed <= m["control_misses"] <= missed + 40, m["control_misses"]
    # About 10 slots ran before the stop and 65 after it: 30 of 2 bits each can only be from after SIGCONT.
    assert shim["admitted_bits"] >= 2 * 30, shim
    assert m["slots"] == slots and "silent" not in m


def test_a_fusion_hung_to_the_end_is_reported_silent_with_the_others_counters(tmp_path):
    slots = 40
    with launcher(tmp_path, "--slots", str(slots), "--mode", "realtime") as la:
        pids = la.wait_ready()
        time.sleep(1.0)
        os.kill(pids["fusion"], signal.SIGSTOP)  # never continued: the launcher's cleanup SIGKILLs it
        rc, out, err = la.result(timeout=60)
    assert rc == 0, err
    m = json.loads(out)
    assert m["silent"] == ["fusion"] and m["slots"] == slots
    # No estimate after the first second: the controller acts on its own prediction from the last one.
    assert m["shim"][0]["admitted_bits"] > 0 and m["controller_missed"] >= slots // 2


def test_a_service_that_exits_early_with_code_0_fails_the_run_naming_it(tmp_path):
    with launcher(tmp_path, "--slots", "100000") as la:
        pids = la.wait_ready()
        os.kill(pids["sensor-0"], signal.SIGTERM)  # a clean stop: exit code 0
        rc, _, err = la.result(timeout=30)  # before: no error, and a 60 s stall
    assert rc == 2 and "service sensor-0 exited with code 0 before the end of the run" in err, err


def test_a_process_hosting_several_sensors_that_dies_fails_the_run_naming_it(tmp_path):
    """Sensors hosted two to a process stand or fall together: the run fails naming the process."""
    with launcher(tmp_path, "--scenario", "paper-multi", "--budget", "4", "--sensors-per-process", "2",
                  "--slots", "100000") as la:
        deadline, hosts = time.time() + 120, {}
        while len(hosts) < 2 or not all(len(set(p)) == 1 and len(p) == 2 for p in hosts.values()):
            assert time.time() < deadline and la.proc.poll() is None, "the sensors never became ready"
            time.sleep(0.1)
            hosts = {f.stem: re.findall(r"sensor-\d INFO ready \(pid (\d+)\)", f.read_text())
                     for f in tmp_path.glob("*/logs/sensors-*.log")}
        assert sorted(hosts) == ["sensors-0-1", "sensors-2-3"]
        la.pids = {name: int(p[0]) for name, p in hosts.items()}
        os.kill(la.pids["sensors-2-3"], signal.SIGKILL)
        rc, _, err = la.result(timeout=30)
    assert rc == 2 and "service sensors-2-3 exited with code -9 before the end of the run" in err, err


def test_a_lockstep_stall_names_the_service_waited_on(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(emulator, "STALL_TIMEOUT", 3.0, raising=False)
    rc = main(["run", *SINGLE, "--slots", "5", "--fault", "0=slow:30", "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "run stalled at slot 0 of 5" in err and "waiting for sensor-0 (slot 0)" in err, err


def _collected_slot(skip: str) -> emulator.Collected:
    """Two sensors, every message of slot 0 (as the services make them) except `skip`'s."""
    c = emulator.Collected(2, Sizes(8, 2, 2), [1, 1], [0, 0])
    cw = [wire.Codeword(0, s, 1, b"\x80") for s in range(2)]
    msgs = {"plant/obs/0": wire.encode_obs(0, 0, False, [1.0]), "plant/obs/1": wire.encode_obs(0, 1, False, [1.0]),
            "rate/grant": wire.encode_grant(0, [1, 1]),
            "sensor/0/tx": wire.encode_codeword(cw[0]), "sensor/1/tx": wire.encode_codeword(cw[1]),
            "link/rx/0": wire.encode_rx(cw[0], wire.RxStatus.ADMITTED, 0),
            "link/rx/1": wire.encode_rx(cw[1], wire.RxStatus.ADMITTED, 0)}
    for topic, data in msgs.items():
        if not topic.startswith(skip):
            emulator._ingest(c, f"scc/run/{topic}", data)
    return c


@pytest.mark.parametrize("skip,who", [("plant/obs/1", "plant"), ("rate/grant", "rate_agent"),
                                      ("sensor/1", "sensor-1"), ("link/rx/0", "link"), ("nothing", "fusion")])
def test_a_stall_is_put_on_the_first_missing_message_of_the_slot(skip, who):
    assert _collected_slot(skip).missing()[0] == who


def test_a_stall_on_the_link_names_the_sensors_whose_codewords_it_holds():
    assert _collected_slot("link/rx/0").missing() == ("link", "slot 0, the codeword of sensor 0")
    assert _collected_slot("link").missing() == ("link", "slot 0, the codewords of sensors 0, 1")
    assert emulator._span(list(range(3, 15))) == "3, 4, 5, 6, ... (12 of them)"


# ---------------------------------------------------------------- item 3: a grant that comes after its codewords

def test_the_shim_judges_a_codeword_by_its_own_slots_grant_even_when_the_grant_comes_later():
    """Realtime, under load: slot 0's codeword (6 bits at r = 2) reaches the shim in time, its grant only after
    the slot's end. It is admitted, not counted over budget against r = 0."""
    scn = load("paper-single")
    spec = RunSpec(run_id="t", scenario=tomllib.loads(dumps(scn)), scheme="dpcm", policy=None, rate=2, budget=None,
                   slots=1, seed=0, mode="realtime")
    node, t0 = FakeNode(), time.time() - 10.0  # slot 0 is long over: everything is judged by its arrival time
    p = spec.period

    async def body() -> None:
        ctx = Context(spec, scn, node, logging.getLogger("link"), None, t0)
        run = link.setup(ctx)
        cw = wire.encode_codeword(wire.Codeword(0, 0, 6, b"\xa4"))
        node.queues["sensor/0/tx"].put_nowait(("k", cw, t0 + 0.2 * p, t0))
        node.queues["rate/grant"].put_nowait(("k", wire.encode_grant(0, [2]), t0 + 1.2 * p, t0))
        await run()

    asyncio.run(body())
    rx = [wire.decode_rx(d) for k, d in node.sent if k == "link/rx/0"]
    assert [(cw.bits, status) for cw, status, _ in rx] == [(6, wire.RxStatus.ADMITTED)]
    stats = wire.decode_json(dict(node.sent)["link/stats"])[1]["sensors"][0]
    assert stats["dropped"] == 0 and stats["admitted_bits"] == 6
