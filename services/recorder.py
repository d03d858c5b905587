"""Recorder: every message under scc/<run-id>/** into one MCAP file (`scc_net.record.recording`).

A chunk is closed at every plant update, so a killed run leaves a file that is
readable up to its last completed slot. It folds what it writes with the launcher's
collector and, once that holds the whole run (lockstep: every slot and every counter;
realtime: every counter), says so on `recorder/stats`: the launcher sends stop only
after that, so a recorder that fell behind is waited for, not killed mid-file. On stop
it takes what is still arriving until the line goes quiet, then writes the summary.
"""
from __future__ import annotations

import asyncio
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

from scc_net.emulator import wire
from scc_net.emulator.launcher import _ingest, collector
from scc_net.record.recording import Recorder
from scc_net.core.scenario import dumps
from scc_net.emulator.service import Context, ServiceError, serve

QUIET_S = 0.2  # on stop: this long without a message and nothing more is in flight


def setup(ctx: Context):
    path = Path(ctx.spec.record)
    with _writing(path):
        rec = Recorder(path, asdict(ctx.spec), dumps(ctx.scn))
    inbox = ctx.node.inbox("**")
    col = collector(ctx.scn, ctx.spec.slots, ctx.realtime)
    acked = False

    def write(item) -> None:
        nonlocal acked
        key, data, t_rx, t_pub = item
        topic = key.split("/", 2)[2]
        if topic == "recorder/stats":
            return  # its own acknowledgement, heard locally
        rec.write(topic, data, t_rx, t_pub)
        if topic == "plant/truth":
            rec.end_slot()
        if not acked:  # after the acknowledgement only the stop is left to come: nothing more to fold
            _ingest(col, key, data)
            if col.complete():
                rec.end_slot()
                ctx.node.put("recorder/stats", wire.encode_json(ctx.spec.slots, {"messages": rec.count}))
                acked = True

    async def record() -> None:
        try:
            while True:
                write(await inbox.get())
        finally:
            try:
                while True:
                    write(await asyncio.wait_for(inbox.get(), QUIET_S))
            except asyncio.TimeoutError:
                pass
            finally:
                rec.close()
                ctx.log.info("wrote %d messages to %s", rec.count, ctx.spec.record)

    async def run() -> None:
        with _writing(path):
            await record()

    return run


@contextmanager
def _writing(path: Path):
    """A write that fails (a full disk, a vanished mount) as one line naming the file. What is on disk stays
    readable up to its last complete slot: every slot's chunk was flushed when it ended."""
    try:
        yield
    except OSError as e:
        raise ServiceError(f"cannot write {path}: {e.strerror or e}") from None


if __name__ == "__main__":
    serve("recorder", setup)
