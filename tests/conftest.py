"""Shared fixtures: one recorded emulation serves the recording, plot and viewer tests.

A run spawns 8 + S processes, most of its time is start-up, so the suite makes it once.
"""
from __future__ import annotations

import contextlib
import io
import json

import pytest

from scc_net.cli import main

RECORDED_SLOTS = 40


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
