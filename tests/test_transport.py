"""The Zenoh node's hand-over from Zenoh's threads to asyncio."""
from __future__ import annotations

import asyncio
from types import SimpleNamespace

from scc_net.emulator import security
from scc_net.emulator.transport import Node

RUN = "20990101-000000-test-s0-0000"


def test_a_token_going_after_the_loop_closed_is_dropped_not_raised(tmp_path):
    """A peer's liveliness token can go (its process exiting) while the launcher's loop is already closed;
    Zenoh printed the callback's RuntimeError as a traceback on the user's terminal."""
    creds = security.issue(RUN, ["launcher"], tmp_path)

    async def open_node():
        node = Node(RUN, "launcher", creds)
        return node, node._on_live(set())

    node, on_live = asyncio.run(open_node())
    node.close()
    gone = SimpleNamespace(key_expr=f"scc/{RUN}/alive/plant", kind=None)
    on_live(gone)  # before: RuntimeError: Event loop is closed


def test_a_lockstep_run_keeps_zenohs_lease_and_a_realtime_run_lapses_in_a_second(tmp_path, monkeypatch):
    """Realtime: a hung service's session lapses in 1 s. Lockstep: 10 s, as Zenoh's own; with 1 s a router
    starved of the CPU for a second (256 sensors starting on 2 cores) dropped every session, and the services,
    their launcher's token gone, stopped. The launcher opens its router, and writes a zenohd's, with its mode's."""
    from scc_net.emulator import launcher
    from scc_net.emulator.service import RunSpec
    from scc_net.emulator.transport import LEASE_MS, zenoh_config

    assert LEASE_MS == {"realtime": 1_000, "lockstep": 10_000}
    creds = security.issue(RUN, ["plant"], tmp_path / "keys")
    assert '"lease":10000' in str(zenoh_config(creds, "scc/x", lease_ms=10_000)).replace(" ", "")
    opened = []
    monkeypatch.setattr(launcher, "Node", lambda *a, **kw: opened.append(kw["lease_ms"]))
    for mode in ("lockstep", "realtime"):
        spec = RunSpec(run_id=RUN, scenario={}, scheme="dpcm", policy=None, rate=2, budget=None, slots=5, seed=0,
                       mode=mode, connect=["tcp/127.0.0.1:7447"])
        launcher._open(spec, creds, ["tcp/127.0.0.1:7447"], None)
        launcher._open(spec, creds, [], tmp_path / f"{mode}.json5")
        assert f'"lease":{LEASE_MS[mode]}' in (tmp_path / f"{mode}.json5").read_text().replace(" ", "")
    assert opened == [10_000, 10_000, 1_000, 1_000]
