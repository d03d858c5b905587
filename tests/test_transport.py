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
