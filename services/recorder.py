"""Recorder: every message under scc/<run-id>/** into one MCAP file (`scc_net.recording`).

A chunk is closed at every plant update, so a killed run leaves a file that is
readable up to its last completed slot. On stop it drains what is still queued
and writes the summary.
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from scc_net.recording import Recorder
from scc_net.scenario import dumps
from scc_net.service import Context, serve


def setup(ctx: Context):
    rec = Recorder(Path(ctx.spec.record), asdict(ctx.spec), dumps(ctx.scn))
    inbox = ctx.node.inbox("**")

    def write(item) -> None:
        key, data, t_rx, t_pub = item
        topic = key.split("/", 2)[2]
        rec.write(topic, data, t_rx, t_pub)
        if topic == "plant/truth":
            rec.end_slot()

    async def run() -> None:
        try:
            while True:
                write(await inbox.get())
        finally:
            while not inbox.empty():
                write(inbox.get_nowait())
            rec.close()
            ctx.log.info("wrote %d messages to %s", rec.count, ctx.spec.record)

    return run


if __name__ == "__main__":
    serve("recorder", setup)
