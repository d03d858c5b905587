"""MCAP recordings: round trip, offline verification, a killed run, info and replay."""
from __future__ import annotations

import asyncio
import base64
import json
import logging
import subprocess
import sys
import time
from pathlib import Path
from typing import Awaitable, Callable

import pytest
from mcap.reader import make_reader

import tomllib

from scc_net.record import recording
from scc_net.record import replay
from scc_net.emulator import security
from scc_net.emulator import wire
from scc_net.core.scenario import load, parse
from scc_net.cli.main import main
from scc_net.emulator.launcher import _ingest, collector
from scc_net.emulator.messages import Sizes
from scc_net.emulator.dataflow import node_names
from scc_net.emulator.service import Context, RunSpec
from scc_net.emulator.transport import Node

from services import recorder

from .conftest import RECORDED_SLOTS, FakeNode, copy_recording, kill_run

SLOTS = RECORDED_SLOTS
SIZES = Sizes.of(load("paper-multi"))


@pytest.fixture
def run(recorded_run) -> dict:
    return recorded_run


def test_file_is_standard_mcap_with_json_schemas(run):
    with open(run["recording"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count > 20 * SLOTS
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        topics = {c.topic for c in summary.channels.values()}
        assert {"plant/truth", "fusion/estimate", "controller/u", "rate/grant", "rate/queue", "link/stats",
                "sensor/0/tx", "link/rx/0", "plant/noise"} <= topics
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["run"]["spec"])["run_id"] == run["run_id"]
        assert parse(tomllib.loads(meta["scenario"]["toml"])) == load("paper-multi")
        for _, ch, msg in reader.iter_messages(topics=["plant/truth"]):
            body = json.loads(msg.data)
            assert msg.log_time > 0 and msg.publish_time > 0 and "slot" in body
            assert abs(msg.log_time - msg.publish_time) < 5e9  # both real clocks


def test_round_trip_codewords_and_metrics(run):
    rec = recording.read(run["recording"])
    assert rec.truncated is None and rec.complete_slots == SLOTS
    sent = {(r.body["slot"], r.body["sensor"]): base64.b64decode(r.body["payload"]) for r in rec.topic("sensor/")
            if r.topic.endswith("/tx")}
    admitted = {(r.body["origin_slot"], r.body["sensor"]): base64.b64decode(r.body["payload"])
                for r in rec.topic("link/rx/") if r.body["status"] == "ADMITTED"}
    assert len(admitted) == 4 * SLOTS and admitted == sent  # every admitted codeword, bit-exact
    for r in rec.records:  # the JSON fields and the stored wire bytes agree
        assert recording.to_json(r.topic, r.raw, rec.sizes) == r.body
    m = replay.info(rec)["metrics"]
    for k in ("lqr_cost", "est_mse", "rec_mse", "codewords_sha256", "bits_per_sensor"):
        assert m[k] == run[k]


def test_verify_passes_then_fails_on_one_flipped_bit(run, tmp_path):
    rec = recording.read(run["recording"])
    assert replay.verify(rec)["ok"]
    bad = tmp_path / "flipped.mcap"
    _rewrite(Path(run["recording"]), bad, topic="link/rx/1", slot=7)
    res = replay.verify(recording.read(bad))
    assert not res["ok"] and res["mismatches"] > 0
    assert any("slot 7" in m for m in res["first_mismatches"])
    assert main(["replay", str(bad), "--verify", "--json"]) == 1


def _rewrite(src: Path, dst: Path, topic: str, slot: int) -> None:
    """Copy a recording, flipping the last payload bit of one message."""
    with copy_recording(src, dst) as (messages, write):
        for ch, msg in messages:
            data = msg.data
            body = json.loads(data)
            if ch.topic == topic and body["slot"] == slot:
                raw = bytearray(base64.b64decode(body["wire"]))
                raw[-1] ^= 0x80  # the 1-bit codeword's only payload bit
                body = recording.to_json(topic, bytes(raw), SIZES)
                data = json.dumps(body).encode()
            write(ch.id, msg, data)


@pytest.mark.realtime
def test_killed_run_is_readable_up_to_the_kill(tmp_path):
    # 100 ms slots (time scale 1): the services' chain fits a slot with room to spare on 2 cores (at 20 ms it
    # does not, and a realtime service skips what it hears too late, so no slot would be complete).
    proc = subprocess.Popen(
        [sys.executable, "-m", "scc_net", "run", "--slots", "100000", "--budget", "4", "--mode", "realtime",
         "--time-scale", "1", "--out", str(tmp_path), "--no-progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 120
        path = None
        while time.time() < deadline:  # until the file holds complete slots (a slow machine takes longer)
            found = list(tmp_path.glob("*/run.mcap"))
            if found and found[0].stat().st_size > 100_000 and recording.read(found[0]).complete_slots > 10:
                path = found[0]
                break
            time.sleep(0.5)
        assert path, "the run never recorded 10 complete slots"
        kill_run(proc, path.parent.name)  # every process of the run at once, recorder included
    finally:
        kill_run(proc, None)  # an assertion before the kill: the run must not outlive the test
    rec = recording.read(path)
    assert rec.truncated is not None and rec.complete_slots > 5
    res = replay.verify(rec)
    assert res["ok"] and res["slots_checked"] == rec.complete_slots
    assert main(["info", str(path), "--json"]) == 0


def test_info_and_errors(run, capsys, tmp_path):
    assert main(["info", run["recording"]]) == 0
    out = capsys.readouterr().out
    assert "paper-multi" in out and "plant/truth" in out
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert main(["info", str(junk)]) == 2
    assert "not an scc-net recording" in capsys.readouterr().err


def test_replay_feeds_a_new_fusion(run, tmp_path):
    """A fresh fusion service, fed only recorded traffic, reproduces the recorded estimates."""
    rec = recording.read(run["recording"])
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    spec = Path(run["run_dir"]) / "spec.json"
    keys = tmp_path / "keys"  # as `replay --credentials keys` makes them; replay reuses them
    security.issue(rec.spec["run_id"], node_names(parse(rec.spec["scenario"]).S, record=True), keys)
    fusion = subprocess.Popen([sys.executable, "-m", "services.fusion", "--spec", str(spec), "--standalone",
                               "--credentials", str(keys / "fusion.json"), "--connect", ep],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        got = asyncio.run(_replay_and_listen(rec, ep, keys))
    finally:
        fusion.terminate()
        fusion.wait(timeout=30)
    want = {r.body["slot"]: r.raw for r in rec.topic("fusion/estimate")}
    assert got == want


async def _replay_and_listen(rec, ep, keys) -> dict[int, bytes]:
    task = asyncio.get_running_loop().run_in_executor(None, lambda: replay.replay(
        rec, speed=0, topics=["plant/noise", "rate/grant", "link/rx", "plant/applied"], listen=[ep],
        wait_for=["fusion", "recorder"], credentials=keys))
    run_id = rec.spec["run_id"]  # the test listens as the recorder would, with its credentials
    listener = Node(run_id, "recorder", security.load(keys / "recorder.json", run_id), connect=[ep])
    est = listener.inbox("fusion/estimate")
    await listener.announce([])
    got: dict[int, bytes] = {}
    try:
        while len(got) < SLOTS:
            _, data, _, _ = await asyncio.wait_for(est.get(), 60)
            got[wire.parse_header(data)[1]] = data
        await task
    finally:
        listener.close()
    return got


def _free_port() -> int:
    from scc_net.emulator.launcher import free_port
    return free_port()


def test_shipped_sample_verifies_against_current_code():
    """scc_net/samples/ must stay decodable by today's codecs, filter and controller (floats within the
    verify tolerance on any machine; tests/test_verify.py has the bit-for-bit check on the kernels that made it),
    and its codewords are the simulator's."""
    sample = Path(__file__).parents[1] / "scc_net/samples/paper-multi-dpcm-b6.mcap"
    rec = recording.read(sample)
    assert rec.truncated is None and rec.complete_slots == 100
    res = replay.verify(rec)
    assert res["ok"], res["first_mismatches"]
    m = replay.info(rec)["metrics"]
    sim_args = ["sim", "--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "6", "--slots", "100",
                "--seed", "1", "--episodes", "1", "--json", "--no-progress"]
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(sim_args) == 0
    ref = json.loads(buf.getvalue())
    assert m["codewords_sha256"] == ref["codewords_sha256"]
    assert m["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)


# ---------------------------------------------------------------- the recorder's end of the run

def _recorder(run: dict, path: Path) -> tuple[list[tuple[str, bytes]], Callable[[], Awaitable[None]], FakeNode]:
    """The recorded run's messages as (key, bytes), the recorder's body for a copy of its spec writing to
    `path`, and its node."""
    rec = recording.read(run["recording"])
    spec = RunSpec(**{**rec.spec, "record": str(path)})
    node = FakeNode()
    body = recorder.setup(Context(spec, spec.scn(), node, logging.getLogger("recorder"), None))
    return [(f"scc/{spec.run_id}/{r.topic}", r.raw) for r in rec], body, node


def test_the_recorder_says_its_file_holds_the_run_only_once_it_does(run, tmp_path):
    """It acknowledges after the run's last message, not before: the launcher sends stop only on that word
    (a stop that overtook the last messages would cut the file's last slot)."""
    msgs, body, node = _recorder(run, tmp_path / "r.mcap")

    async def go() -> list[int]:
        task = asyncio.ensure_future(body())
        acks = []
        for i, (key, data) in enumerate(msgs):
            node.queues["**"].put_nowait((key, data, 0.0, 0.0))
            await asyncio.sleep(0)
            acks += [i] * sum(k == "recorder/stats" for k, _ in node.sent[len(acks):])
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return acks

    acks = asyncio.run(go())
    last = max(i for i, (key, _) in enumerate(msgs) if not key.endswith("/ctl"))  # the stop came after
    assert acks == [last]  # once, on the run's last message
    assert recording.read(tmp_path / "r.mcap").complete_slots == SLOTS


def test_the_recorder_on_stop_keeps_what_is_still_arriving(run, tmp_path):
    """Messages that land just after stop (Zenoh's callbacks still queued on the loop) go into the file."""
    msgs, body, node = _recorder(run, tmp_path / "r.mcap")

    async def go() -> None:
        task = asyncio.ensure_future(body())
        for key, data in msgs[:-20]:
            node.queues["**"].put_nowait((key, data, 0.0, 0.0))
        await asyncio.sleep(0.05)
        task.cancel()
        loop = asyncio.get_running_loop()
        for key, data in msgs[-20:]:
            loop.call_soon(node.queues["**"].put_nowait, (key, data, 0.0, 0.0))
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(go())
    rec = recording.read(tmp_path / "r.mcap")
    assert len(rec.records) == len(msgs) and rec.truncated is None and rec.complete_slots == SLOTS


def test_the_launcher_of_a_recorded_run_waits_for_the_recorder(run):
    """Every message of the run is in, yet a recorded run is complete only with the recorder's word."""
    rec = recording.read(run["recording"])
    col = collector(RunSpec(**rec.spec).scn(), SLOTS, recorded=True)
    for r in rec:
        _ingest(col, f"scc/x/{r.topic}", r.raw)
    assert col.folded == SLOTS and not col.complete() and col.missing()[0] == "recorder"
    _ingest(col, "scc/x/recorder/stats", wire.encode_json(SLOTS, {"messages": len(rec.records)}))
    assert col.complete()
