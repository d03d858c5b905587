"""Who may join a run and what each service may publish (`scc_net.emulator.security`).

The router and its clients are opened in this process (Zenoh sessions, no services): seconds.
One real run is attacked from outside while it runs.
"""
from __future__ import annotations

import asyncio
import json
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
import torch
import zenoh

from scc_net.emulator import security
from scc_net.emulator import wire
from scc_net.cli.main import main
from scc_net.emulator.launcher import free_port
from scc_net.emulator.dataflow import node_names
from scc_net.emulator.service import RunSpec, serve
from scc_net.emulator.transport import Node, TransportError, write_router_config

from .conftest import cli_json

pytestmark = pytest.mark.realtime

RUN = "20990101-000000-test-s0-0000"
SERVICES = node_names(2, record=True)
# One key each service publishes on, and the launcher's.
KEYS = {"plant": "plant/truth", "sensor-0": "sensor/0/tx", "sensor-1": "sensor/1/tx", "link": "link/rx/0",
        "fusion": "fusion/estimate", "controller": "controller/u", "rate_agent": "rate/grant", "recorder": "recorder/stats",
        "launcher": "ctl"}


def _plain(mode: str, endpoint: str, timeout_ms: int | None = None) -> zenoh.Config:
    """A Zenoh session as anyone on this machine can open one, knowing only the endpoint (spec.json has it)."""
    cfg = zenoh.Config()
    if timeout_ms is not None:
        cfg.insert_json5("connect/timeout_ms", str(timeout_ms))
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return cfg


async def _settle(seconds: float = 0.5) -> None:
    await asyncio.sleep(seconds)


def test_a_session_without_the_runs_credentials_connects_to_nothing(tmp_path):

    async def go() -> tuple[list, list]:
        ep = f"tcp/127.0.0.1:{free_port()}"
        router = Node(RUN, "launcher", security.issue(RUN, SERVICES, tmp_path), listen=[ep])
        got = router.inbox("**")
        wrong = security.Credentials(RUN, "sensor-0", "not-the-password")
        with pytest.raises(TransportError, match=f"sensor-0: cannot open a Zenoh session \\(connect {ep}\\)"):
            Node(RUN, "sensor-0", wrong, connect=[ep], connect_timeout_ms=1000)  # how long a refused client tries
        with pytest.raises(zenoh.ZError):
            zenoh.open(_plain("client", ep, timeout_ms=1000))
        peer = zenoh.open(_plain("peer", ep))  # a peer opens anyway, and keeps trying in the background
        heard = []
        sub = peer.declare_subscriber(f"scc/{RUN}/**", lambda s: heard.append(s.payload.to_bytes()))
        await _settle()
        for key in KEYS.values():
            peer.put(f"scc/{RUN}/{key}", b"forged")
        router.put("ctl", b"secret")
        await _settle()
        sub.undeclare()
        peer.close()
        arrived = []
        while not got.empty():
            arrived.append(got.get_nowait()[0])
        router.close()
        return arrived, heard

    arrived, heard = asyncio.run(go())
    assert arrived == [f"scc/{RUN}/ctl"]  # the router's own message only
    assert set(heard) == {b"forged"}  # its own puts, heard locally; never the router's


def zenohd_stand_in(config: Path) -> zenoh.Session:
    """What `zenohd -c FILE` runs (zenohd is not installed here): a Zenoh router opened from that very file."""
    return zenoh.open(zenoh.Config.from_file(str(config)))


@pytest.mark.parametrize("router", ["launcher", "zenohd"])
def test_each_service_publishes_only_its_own_keys(tmp_path, router):
    """Every service puts on every other's key: only its own arrive, at the launcher and at other services,
    whether the launcher is the router or a client of a `zenohd` run from `transport.write_router_config`."""
    async def go() -> tuple[set, set, set]:
        ep = f"tcp/127.0.0.1:{free_port()}"
        creds, zenohd = security.issue(RUN, SERVICES, tmp_path / "keys"), None
        if router == "launcher":
            launcher = Node(RUN, "launcher", creds, listen=[ep])
        else:
            router_creds, client = security.hand_over(creds, tmp_path / "zenohd.json5.users")
            write_router_config(router_creds, f"scc/{RUN}", [ep], tmp_path / "zenohd.json5")
            zenohd = zenohd_stand_in(tmp_path / "zenohd.json5")
            launcher = Node(RUN, "launcher", client, connect=[ep])
        at_router = launcher.inbox("**")
        nodes = {n: Node(RUN, n, security.load(tmp_path / "keys" / f"{n}.json", RUN, n), connect=[ep])
                 for n in SERVICES}
        at_recorder = nodes["recorder"].inbox("**")
        tokens = set()
        nodes["recorder"]._subs.append(nodes["recorder"].session.liveliness().declare_subscriber(
            f"scc/{RUN}/alive/**", lambda s: tokens.add(str(s.key_expr).rsplit("/", 1)[1]), history=True))
        await _settle()
        for name, node in nodes.items():
            for key in KEYS.values():
                node.put(key, name.encode())
            if name != "recorder":  # it listens: its own token it would see locally
                node._tokens.append(node.session.liveliness().declare_token(node.key("alive/launcher")))  # forged
        nodes["sensor-0"]._tokens.append(nodes["sensor-0"].session.liveliness().declare_token(
            nodes["sensor-0"].key("alive/sensor-0")))  # its own
        await _settle()

        def drain(q: asyncio.Queue, me: str | None) -> set:
            out = set()
            while not q.empty():
                key, data, _, _ = q.get_nowait()
                if data.decode() != me:  # a session hears its own puts locally: not the router's doing
                    out.add((key.split("/", 2)[2], data.decode()))
            return out

        heard = drain(at_router, None), drain(at_recorder, "recorder")
        for node in (*nodes.values(), launcher):
            node.close()
        if zenohd is not None:
            zenohd.close()
        return *heard, tokens

    at_router, at_recorder, tokens = asyncio.run(go())
    own = {(key, name) for name, key in KEYS.items() if name in SERVICES}
    assert at_router == own
    assert at_recorder == own - {("recorder/stats", "recorder")}  # its own it hears locally, and drain skips
    assert tokens == {"sensor-0"}  # the forged alive/launcher tokens were dropped


@pytest.mark.parametrize("damage,message", [
    (lambda p: p.chmod(0o644), "credentials readable by others (mode 644); chmod 600 it"),
    (lambda p: p.write_text("[]"), "not a credentials file"),
    (lambda p: p.unlink(), "cannot read credentials"),
])
def test_a_bad_credentials_file_is_one_line_naming_it(tmp_path, damage, message):
    security.issue(RUN, SERVICES, tmp_path)
    path = tmp_path / "fusion.json"
    damage(path)
    with pytest.raises(security.CredentialsError, match="^" + re.escape(f"{path}: {message}")):
        security.load(path, RUN, "fusion")


def test_credentials_of_another_run_or_service_are_refused(tmp_path):
    security.issue(RUN, SERVICES, tmp_path)
    path = tmp_path / "fusion.json"
    with pytest.raises(security.CredentialsError, match=f"{path}: credentials for run {RUN}, not other-run"):
        security.load(path, "other-run", "fusion")
    with pytest.raises(security.CredentialsError, match=f"{path}: credentials of fusion, not link"):
        security.load(path, RUN, "link")
    assert {p.stat().st_mode & 0o777 for p in tmp_path.iterdir()} == {0o600}


def test_replay_with_another_runs_credentials_is_one_line(capsys, tmp_path):
    sample = Path(__file__).parents[1] / "scc_net/samples/paper-multi-dpcm-b6.mcap"
    security.issue("another-run", SERVICES, tmp_path)
    assert main(["replay", str(sample), "--speed", "0", "--credentials", str(tmp_path),
                 "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 2
    err = capsys.readouterr().err.strip()
    from scc_net.record import recording
    from scc_net.record import replay
    run_id = replay.info(recording.read(sample))["run_id"]
    assert err == f"scc-net: error: {tmp_path / 'launcher.json'}: credentials for run another-run, not {run_id}"


def _attack(out: Path, keys: Path, done: threading.Event, sent: list[int]) -> None:
    """What the issue did from another process: read the endpoint from spec.json, forge codewords and the
    shim's verdicts for every slot, grants of r = 6 and a stop; and all but sensor-0's codewords again with
    sensor-0's stolen credentials. `sent`: rounds of forgeries per session."""
    while not done.is_set() and not (specs := list(out.glob("*/spec.json"))):
        time.sleep(0.01)
    if done.is_set():
        return
    spec = json.loads(specs[0].read_text())
    prefix, ep = f"scc/{spec['run_id']}", spec["connect"][0]
    creds = None
    while not done.is_set() and creds is None:  # steal first: the file lives only while the services start
        for f in keys.glob("*/sensor-0.json"):
            try:
                creds = json.loads(f.read_text())
            except (OSError, ValueError):
                pass  # being written, or already deleted
        time.sleep(0.002)
    sessions = [zenoh.open(_plain("peer", ep))]
    if creds is not None:
        cfg = _plain("client", ep)
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": creds["user"], "password": creds["password"]}))
        sessions.append(zenoh.open(cfg))
    while not done.is_set():
        for i, z in enumerate(sessions):
            for t in range(spec["slots"]):
                cw = wire.Codeword(t, 0, 1, b"\x80")
                if i == 0:  # sensor-0's own key is its credentials' to use
                    z.put(f"{prefix}/sensor/0/tx", wire.encode_codeword(cw))
                z.put(f"{prefix}/link/rx/0", wire.encode_rx(cw, wire.RxStatus.ADMITTED, delivered=t))
                z.put(f"{prefix}/rate/grant", wire.encode_grant(t, [6]))
            z.put(f"{prefix}/ctl", wire.encode_json(0, {"cmd": "stop"}))
            sent[i] += 1
        time.sleep(0.02)
    for z in sessions:
        z.close()


def test_a_run_attacked_from_outside_is_the_simulators(capsys, tmp_path, monkeypatch):
    """Forged codewords, grants and stops, from a session with no credentials and from one with sensor-0's,
    change nothing: the run equals `sim`, the shim saw nothing extra, and the credentials are gone after."""
    keys = tmp_path / "tmp"
    keys.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(keys))  # where the launcher puts the run's credentials
    args = ["--scenario", "paper-single", "--scheme", "dpcm", "--rate", "2", "--slots", "25", "--seed", "3"]
    done, sent = threading.Event(), [0, 0]
    attacker = threading.Thread(target=_attack, args=(tmp_path, keys, done, sent))
    attacker.start()
    try:
        emu = cli_json(capsys, "run", *args, "--out", str(tmp_path), "--no-record")
    finally:
        done.set()
        attacker.join(30)
    ref = cli_json(capsys, "sim", *args, "--episodes", "1")
    assert min(sent) > 0
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert emu["bits_per_sensor"] == ref["bits_per_sensor"]
    shim = emu["shim"][0]
    assert shim["malformed"] == shim["dropped"] == 0 and shim["header_bytes"] == (wire.CODEWORD_HEADER_BYTES + wire.ACK_BYTES) * 25
    assert list(keys.iterdir()) == []


def test_a_run_through_a_zenohd_is_the_simulators(capsys, tmp_path):
    """`run --zenohd FILE --connect EP`: the launcher writes the router's configuration (0600) and waits; the
    router started from it carries the whole run, which equals `sim`, and lets no one without the run's
    credentials in."""
    ep, config = f"tcp/127.0.0.1:{free_port()}", tmp_path / "zenohd.json5"
    done, box = threading.Event(), {}

    def start_router() -> None:
        while not done.is_set() and not config.exists():  # written last, whole (security.write_private)
            time.sleep(0.05)
        if not done.is_set():
            box["router"] = zenohd_stand_in(config)
            while not done.is_set() and not (specs := list(tmp_path.glob("*/spec.json"))):
                time.sleep(0.05)  # written once the launcher is in
            if done.is_set():
                return
            run_id = json.loads(specs[0].read_text())["run_id"]
            outsider = zenoh.open(_plain("peer", ep))  # a client without credentials is not even let open
            while not done.is_set():
                for t in range(25):
                    outsider.put(f"scc/{run_id}/rate/grant", wire.encode_grant(t, [6]))
                time.sleep(0.01)
            outsider.close()

    thread = threading.Thread(target=start_router)
    thread.start()
    args = ["--scenario", "paper-single", "--scheme", "dpcm", "--rate", "2", "--slots", "25", "--seed", "3"]
    try:
        emu = cli_json(capsys, "run", *args, "--out", str(tmp_path), "--no-record", "--zenohd", str(config),
                       "--connect", ep)
    finally:
        done.set()
        thread.join(30)
        if "router" in box:
            box["router"].close()
    ref = cli_json(capsys, "sim", *args, "--episodes", "1")
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert config.stat().st_mode & 0o777 == 0o600 and Path(f"{config}.users").stat().st_mode & 0o777 == 0o600
    assert json.loads(config.read_text())["access_control"]["default_permission"] == "deny"


def test_zenohd_without_connect_is_refused(capsys, tmp_path):
    assert main(["run", "--slots", "5", "--budget", "4", "--zenohd", str(tmp_path / "z.json5"),
                 "--out", str(tmp_path)]) == 2
    assert "--zenohd: takes --connect ENDPOINT" in capsys.readouterr().err


def test_a_service_with_a_bad_credentials_file_exits_naming_it(tmp_path, monkeypatch):
    """`python -m services.fusion --credentials FILE` (its `serve`, in this process: no interpreter start)."""
    spec = RunSpec(run_id=RUN, scenario={}, scheme="dpcm", policy=None, rate=2, budget=None, slots=1, seed=0)
    spec.save(tmp_path / "spec.json")
    security.issue(RUN, SERVICES, tmp_path)
    (tmp_path / "fusion.json").chmod(0o640)
    monkeypatch.setattr(sys, "argv", ["fusion", "--spec", str(tmp_path / "spec.json"),
                                      "--credentials", str(tmp_path / "fusion.json")])
    threads = torch.get_num_threads()
    try:
        with pytest.raises(SystemExit) as e:
            serve("fusion", lambda ctx: pytest.fail("set up without credentials"))
    finally:
        torch.set_num_threads(threads)  # serve sets a service's 1
    assert e.value.code == f"fusion: {tmp_path / 'fusion.json'}: credentials readable by others (mode 640); chmod 600 it"


def test_a_private_file_is_written_whole_or_not_at_all(tmp_path):
    """A reader that sees the file (a `zenohd -c FILE` started the moment it appears) never finds it empty or
    half-written: a write that fails leaves the former file as it was, and nothing beside it."""
    path = tmp_path / "zenohd.json5"
    security.write_private(path, "{old: 1}")
    with pytest.raises(UnicodeEncodeError):
        security.write_private(path, "{new: 1} \ud800")  # a lone surrogate: the text cannot be written
    assert path.read_text() == "{old: 1}" and path.stat().st_mode & 0o777 == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["zenohd.json5"]
    with pytest.raises(UnicodeEncodeError):
        security.write_private(tmp_path / "new.json5", "\ud800")
    assert not (tmp_path / "new.json5").exists()
