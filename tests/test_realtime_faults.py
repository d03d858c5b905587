"""A service stopped mid-run in realtime: the loop comes back, every miss is counted where it happened, and
the recording verifies with the run's own metrics.

The multi-process tests run bench/stall.py's run (paper-multi, dpcm, budget 8, 200 slots of 100 ms, seed 0)
once fault-free and once per stopped service (SIGSTOP at slot 40 for 4 s, then SIGCONT): five realtime runs
one after another, about 2.5 minutes. Not overlapped: on a slower CPU (an AMD EPYC of 2.45 GHz) a run's start-up
takes longer than any stagger leaves it, and the fault-free run then counts tens of estimates late.

What "comes back" means here, measured (bench/stall.py, bench/blackout.py): the estimation error over slots
120..199 is within 1.2x of the fault-free run's (a fusion that skips the slots it missed desynchronises dpcm,
and the error grows without bound: 41 458 at slot 190 against about 50). The stage cost over 120..199 is 1.0x to 1.8x the fault-free run's: a stall leaves the
controller blind for 40+ slots, and the plant itself needs until about slot 130 to recover from that (the
simulator with every sensor silent in those slots, an ideal stall, has the same excess in 120..129). The
bounds, 1.5x for the estimation error, which a desynchronised decoder breaks at once, and 3x for the cost
(a skipping fusion: 300x), leave room for a slower machine, whose fusion takes longer to catch up.
"""
from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest

from bench.stall import TAIL, launch, slot_series
from scc_net.emulator import launcher as emulator
from scc_net.record import recording
from scc_net.record import replay
from scc_net.emulator import wire
from scc_net.emulator.service import History, Inbox
from scc_net.emulator.messages import Sizes
from scc_net.emulator.shim import Once

from .conftest import FakeNode

pytestmark = pytest.mark.realtime

STALLED = ("fusion", "link", "sensor-0", "controller")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """name (None: fault-free) -> (the run's JSON, its recording, the slot the stop began at)."""
    out: dict = {}
    for name in (None, *STALLED):
        done, at = launch(tmp_path_factory.mktemp(name or "base"), name)
        assert done.returncode == 0, (name, done.stderr[-2000:])
        m = json.loads(done.stdout)
        out[name] = (m, Path(m["recording"]), at)
    return out


@pytest.mark.parametrize("name", ["fusion", "link", "sensor-0"])
def test_after_a_4_s_stall_the_loop_comes_back_to_its_fault_free_level(runs, name):
    """Over slots 120..199, or from 40 slots after the fusion has caught up if that is later: the plant, driven
    far off while the controller was blind, needs about 35 slots after the catch-up to settle (bench/stall.py:
    the estimation error over 20-slot windows is 250 then 115 against 40 to 70), and a loaded machine decodes
    the backlog slower. A desynchronised decoder never comes back however long it is given."""
    (_, base, _), (m, path, at) = runs[None], runs[name]
    assert 38 <= at <= 44, at
    start = max(TAIL.start, at + m["estimates_late"] + 40)
    assert start <= 160, f"the fusion caught up only at slot {start - 40}"
    tail = slice(start, TAIL.stop)
    base_cost, base_err = slot_series(base)
    cost, err = slot_series(path)
    err_ratio = np.nanmean(err[tail]) / np.nanmean(base_err[tail])
    cost_ratio = np.nanmean(cost[tail]) / np.nanmean(base_cost[tail])
    print(f"{name}: estimation error {err_ratio:.2f}x, cost {cost_ratio:.2f}x fault-free over slots {start}..199")
    counters = {k: m[k] for k in ("estimates_late", "controller_missed", "control_misses", "stalls")}
    assert err_ratio < 1.5 and cost_ratio < 3.0, (err_ratio, cost_ratio, start, counters)


@pytest.mark.parametrize("name", STALLED)
def test_the_run_names_the_stalled_service_and_for_how_long(runs, name):
    m, _, at = runs[name]
    stall = m["stalls"][name]
    assert 3.8 <= stall["seconds"] <= 6.0 and abs(stall["from_slot"] - at) <= 2, m["stalls"]
    # Another service may be reported starved of the CPU for a moment while the backlog is worked off.
    assert all(s["seconds"] < 2.0 for other, s in m["stalls"].items() if other != name), m["stalls"]
    assert "silent" not in m


def test_each_miss_is_counted_where_it_happened(runs):
    fused, linked, sensed, controlled = (runs[n][0] for n in STALLED)
    assert fused["estimates_late"] >= 30 and runs[None][0]["estimates_late"] <= 5  # a loaded machine: a few
    assert controlled["control_misses"] >= 30  # the plant coasted while the controller was stopped
    # Controlled on its prediction; the plant coasts only where the catch-up starves the controller of the CPU
    # for the last tenth of a slot (0 to 4 slots here).
    assert fused["control_misses"] <= 10 and fused["controller_missed"] >= 30
    assert all(s["deadline_misses"] >= 30 for s in linked["shim"])
    # The others miss a handful at most, while the stopped one works off its backlog beside them on 2 cores.
    assert sensed["shim"][0]["deadline_misses"] >= 30 and all(s["deadline_misses"] <= 5 for s in sensed["shim"][1:])


@pytest.mark.parametrize("name", STALLED)
def test_a_stalled_runs_recording_verifies_and_info_gives_the_runs_metrics(runs, name):
    m, path, _ = runs[name]
    ver = replay.verify(recording.Stream(path))
    assert ver["ok"], ver["first_mismatches"]
    info = replay.info(recording.Stream(path))
    assert info["slots_complete"] == 200
    for key in ("bits_per_slot", "codewords_sha256"):
        assert info["metrics"][key] == m[key], key
    assert info["metrics"]["lqr_cost"] == pytest.approx(m["lqr_cost"], rel=replay.RTOL)
    assert info["shim"] == m["shim"]


# ---------------------------------------------------------------- the pieces, in-process

def test_once_counts_each_sensor_slot_once_whatever_the_order():
    once = Once(2)
    seen = [once.first(0, k) for k in (1, 2, 0, 2, 1, 3, 0)] + [once.first(1, 0)]
    assert seen == [True, True, True, False, False, True, False, True]
    assert once.below == [4, 1] and once.above == [set(), set()]


def _ack(t: int) -> bytes:
    return wire.encode_ack(t, 0, 2)


def _deliver(node: FakeNode, suffix: str, data: bytes) -> None:
    node.inbox(suffix).put_nowait((suffix, data, 0.0, 0.0))


def test_a_reader_that_lost_a_message_asks_again_and_gets_it_from_the_history():
    async def go():
        reader, writer = FakeNode(), FakeNode()
        inbox = Inbox(reader, "link/ack/0", 10, asker="sensor/0")
        history = History(writer, ("link/ack/",))
        for t in range(4):
            history.put("link/ack/0", _ack(t))
        for t in (0, 2, 3):  # slot 1's was lost on the way
            _deliver(reader, "link/ack/0", _ack(t))
        assert (await inbox.need(0, timeout=1.0))[0] == _ack(0)
        task = asyncio.create_task(inbox.need(1, timeout=5.0))
        await asyncio.sleep(0.1)  # it finds 2 and 3 came first: 1 is lost
        (topic, request), = [(k, d) for k, d in reader.sent if k.endswith("/resend")]
        assert topic == "sensor/0/resend" and wire.decode_json(request)[1] == {"topic": "link/ack/0", "from": 1}
        history.answer(request)
        assert [wire.decode_ack(d)[0] for _, d in writer.sent[4:]] == [1, 2, 3] and history.resent == 3
        for _, d in writer.sent[4:]:
            _deliver(reader, "link/ack/0", d)
        assert (await task)[0] == _ack(1)
        assert (await inbox.get(2))[0] == _ack(2)  # the copy of 2 is dropped, not handed out twice
        assert (await inbox.get(3))[0] == _ack(3)
        assert await inbox.get(4, time.time() + 0.05) is None and inbox.stale == 2  # the copies, dropped
    asyncio.run(go())


def test_a_malformed_resend_request_is_ignored():
    history = History(FakeNode(), ("link/ack/",))
    history.put("link/ack/0", _ack(0))
    for bad in (b"junk", wire.encode_json(0, {"topic": "link/ack/0"}), wire.encode_json(0, {"from": "x"})):
        history.answer(bad)
    assert history.resent == 0


def _truth(t: int, cost: float) -> bytes:
    return wire.encode_floats(wire.T.TRUTH, t, np.zeros(8), np.zeros(8), np.zeros(2), np.array([cost, 0.0]))


def test_a_truth_sent_again_after_later_slots_still_counts_in_realtime():
    """A plant back from a stop publishes again what its lapsed session lost, after later slots."""
    c = emulator.Collected(8, Sizes(8, 2, 1), [1], [0], realtime=True)
    for t in (0, 1, 3, 4, 5, 6, 7):
        emulator._ingest(c, "scc/run/plant/truth", _truth(t, 1.0))
    emulator._ingest(c, "scc/run/plant/truth", _truth(2, 1.0))
    assert emulator.summarize(c, 0)["lqr_cost"] == pytest.approx(1.0)


def test_a_link_message_sent_again_is_counted_once_in_the_run_and_in_verify():
    c = emulator.Collected(4, Sizes(8, 2, 1), [1], [0], realtime=True)
    rx = [wire.encode_rx(wire.Codeword(t, 0, 3, b"\xe0"), wire.RxStatus.ADMITTED, t) for t in range(4)]
    for t in (0, 2, 3, 1, 2, 3):  # 1 lost live, then sent again with 2 and 3
        emulator._ingest(c, "scc/run/link/rx/0", rx[t])
    assert c.rx_counted.below == [4]
    assert emulator.summarize(c, 0)["bits_per_slot"] == pytest.approx(3.0)


def test_a_service_back_from_a_stop_puts_again_only_if_its_session_lapsed(monkeypatch):
    """Back from a stop, a service whose session was renewed meanwhile publishes again what it put since just
    before it; one whose session held lost nothing and publishes nothing again (at 128 sensors on two cores
    every service was starved past LAPSE_S often, and their copies kept a lockstep run from progressing)."""
    from scc_net.emulator import service

    monkeypatch.setattr(service, "LAUNCHER_GRACE", 0.2)
    monkeypatch.setattr(service, "PUT_AGAIN_AFTER", (0.0, 0.01))

    class Node:
        def __init__(self, opened_at: float):
            self.opened_at, self.calls = opened_at, []

        def put_again(self, since: float) -> int:
            self.calls.append(since)
            return 3

    t = time.time()
    held, renewed = Node(t - 60), Node(t - 60)
    health = service.Health(held), service.Health(renewed)

    async def stop_ends() -> None:
        async def reconnect() -> None:
            await asyncio.sleep(0.05)
            renewed.opened_at = time.time()

        await asyncio.gather(health[0]._publish_again(t - 1), health[1]._publish_again(t - 1), reconnect())

    asyncio.run(stop_ends())
    assert held.calls == [] and health[0].put_again == 0
    assert renewed.calls == [t - 1, t - 1] and health[1].put_again == 6
