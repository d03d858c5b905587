"""Several hosts for real: the services in Linux network namespaces joined by veth pairs.

`hub` holds the launcher (the run's router, on tcp/0.0.0.0:7447 of its own namespace) and the
services it starts; the others hold services started by hand from the command lines that
`--external` prints, plus `--connect` to the hub's address on their link, as on another host.
Each namespace has its own address in 10.251.0.0/16; the test makes them and removes them.
This kernel has tbf (rate limits) but not netem: links are shaped in rate only, and delay and
loss stay the shim's seeded ones. Needs root and `ip netns` (CI has both); skipped otherwise.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scc_net.cli.main import main

from .conftest import cli_json

pytestmark = pytest.mark.realtime

REPO = Path(__file__).parents[1]
PORT = 7447  # free in namespaces of our own


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Hosts:
    """Namespaces `hub` plus one per other host, each joined to hub by a veth pair on its own /24."""

    def __init__(self, others: list[str]):
        tag = f"scc{os.getpid() % 100000}"
        self.hub = f"{tag}-hub"
        self.ns = {o: f"{tag}-{o}" for o in others}
        self.made: list[str] = []
        self.address: dict[str, str] = {}  # other -> the hub's address on its link
        self.dev: dict[str, str] = {}  # other -> its end of the veth pair

    def __enter__(self) -> "Hosts":
        try:
            for ns in (self.hub, *self.ns.values()):
                _ip("netns", "add", ns)
                self.made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for i, (other, ns) in enumerate(self.ns.items(), start=1):
                hub_dev, dev = f"h{i}", f"v{i}"
                _ip("link", "add", hub_dev, "netns", self.hub, "type", "veth", "peer", "name", dev, "netns", ns)
                _ip("-n", self.hub, "addr", "add", f"10.251.{i}.1/24", "dev", hub_dev)
                _ip("-n", ns, "addr", "add", f"10.251.{i}.2/24", "dev", dev)
                _ip("-n", self.hub, "link", "set", hub_dev, "up")
                _ip("-n", ns, "link", "set", dev, "up")
                self.address[other], self.dev[other] = f"10.251.{i}.1", dev
        except subprocess.CalledProcessError as e:
            self.__exit__()
            pytest.skip(f"cannot make network namespaces here: {' '.join(e.cmd)}: {e.stderr.strip()}")
        return self

    def __exit__(self, *exc) -> None:
        for ns in self.made:  # deleting a namespace deletes its veth ends and addresses
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def tc(self, other: str, *args: str) -> str:
        """`tc ARGS` on `other`'s end of its link (ARGS with `{dev}` where the device goes)."""
        argv = [a.format(dev=self.dev[other]) for a in args]
        return subprocess.run(["ip", "netns", "exec", self.ns[other], "tc", *argv], check=True, capture_output=True,
                              text=True).stdout


@pytest.fixture
def hosts_needed():
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` (iproute2): cannot make network namespaces")


def _run(hosts: Hosts, tmp_path: Path, args: list[str], placement: dict[str, str], on_ready=None) -> dict:
    """`scc-net run ARGS` in hub, with each service of `placement` (service -> other host) started in that
    namespace from the command line the launcher prints; `on_ready()` once those services are ready."""
    err = tmp_path / "launcher.err"
    launcher = subprocess.Popen(
        ["ip", "netns", "exec", hosts.hub, sys.executable, "-m", "scc_net", "run", *args, "--listen",
         f"tcp/0.0.0.0:{PORT}", *[f"--external={n}" for n in placement], "--out", str(tmp_path), "--json",
         "--no-progress"], stdout=subprocess.PIPE, stderr=err.open("w"), cwd=REPO, text=True)
    procs: dict[str, subprocess.Popen] = {}
    try:
        deadline = time.time() + 60
        while len(procs) < len(placement) and time.time() < deadline and launcher.poll() is None:
            for name, cmd in re.findall(r"^scc-net: start (\S+): (.*)$", err.read_text(), re.M):
                if name not in procs:
                    other = placement[name]
                    procs[name] = subprocess.Popen(
                        ["ip", "netns", "exec", hosts.ns[other], *shlex.split(cmd), "--connect",
                         f"tcp/{hosts.address[other]}:{PORT}"], cwd=REPO,
                        stdout=(tmp_path / f"{name}.log").open("w"), stderr=subprocess.STDOUT)
            time.sleep(0.05)
        assert len(procs) == len(placement), err.read_text()
        if on_ready is not None:
            while not all("ready" in (tmp_path / f"{n}.log").read_text() for n in procs):
                assert launcher.poll() is None and time.time() < deadline, err.read_text()
                time.sleep(0.02)
            on_ready()
        out, _ = launcher.communicate(timeout=120)
        assert launcher.returncode == 0, err.read_text()
        for p in procs.values():  # they leave on the launcher's stop
            p.wait(timeout=15)
        return json.loads(out)
    finally:
        for p in (launcher, *procs.values()):
            if p.poll() is None:
                p.kill()
                p.wait()


def test_lockstep_across_three_hosts_equals_the_simulator(capsys, tmp_path, hosts_needed):
    args = ["--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "6", "--slots", "25", "--seed", "5"]
    # One service on each other host (each is a fresh interpreter importing torch: seconds): codewords cross
    # from sensors to the hub's shim, the shim's verdicts from the hub to the estimator, estimates back.
    placement = {"sensor-0": "sensors", "fusion": "estimator"}
    with Hosts(["sensors", "estimator"]) as hosts:
        emu = _run(hosts, tmp_path, [*args, "--mode", "lockstep"], placement)
    ref = cli_json(capsys, "sim", *args, "--episodes", "1")
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert emu["est_mse"] == pytest.approx(ref["est_mse"], rel=1e-9)
    assert emu["bits_per_sensor"] == ref["bits_per_sensor"]
    for name in placement:  # they really ran over there
        assert "ready" in (tmp_path / f"{name}.log").read_text()


def test_realtime_misses_follow_a_tbf_rate_limit(tmp_path, hosts_needed):
    """Sensor 0 behind 4 kbit/s (500 B/s, bursts of 1600 B): every 100 ms it sends a 11-byte codeword in
    a packet of about 90 bytes with Zenoh's, TCP's and IP's headers, and acks what it receives: about
    150 B per slot, three times what the link carries. After the first burst's ten or so slots its
    codewords queue past the 50 ms deadline. Sensors 1-3, on the hub, keep up."""
    if shutil.which("tc") is None:
        pytest.skip("no `tc` (iproute2): cannot shape the link")
    slots = 50
    placement = {"sensor-0": "sensors"}
    with Hosts(["sensors"]) as hosts:
        def shape() -> None:  # once the sensor is in, so that its start-up is not the slow part
            hosts.tc("sensors", "qdisc", "add", "dev", "{dev}", "root", "tbf", "rate", "4kbit", "burst", "1600",
                     "latency", "200ms")

        m = _run(hosts, tmp_path, ["--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "4", "--slots",
                                   str(slots), "--mode", "realtime", "--deadline", "0.5"], placement, shape)
        stats = hosts.tc("sensors", "-s", "qdisc", "show", "dev", "{dev}")
    limited, free = m["shim"][0], m["shim"][1:]
    assert limited["deadline_misses"] >= 0.6 * slots, (m["shim"], stats)
    assert all(c["deadline_misses"] <= 0.2 * slots for c in free), [c["deadline_misses"] for c in m["shim"]]
    assert int(re.search(r"overlimits (\d+)", stats)[1]) > 0, stats  # the limit was what held them


def test_an_unknown_external_service_is_one_line(capsys, tmp_path):
    assert main(["run", "--scenario", "paper-single", "--slots", "5", "--external", "sensor-3", "--out",
                 str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("scc-net: error: --external sensor-3: not a service of this run (plant, sensor-0, link, fusion, "
                   "controller, rate_agent, recorder)")
    assert list(tmp_path.iterdir()) == []
