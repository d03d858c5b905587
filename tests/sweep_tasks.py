"""Point functions for tests/test_sweep.py, importable by name (by pool and Ray workers alike): a compare point
that, when a trigger file for it exists, removes it and kills its own worker, raises, or Ctrl-C's the driver."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from scc_net.study.compare import compare_point


def trigger(triggers: str | Path, action: str, p: tuple) -> Path:
    """The file that makes point p (scheme, ..., r) do `action` (kill, fail, interrupt) once."""
    return Path(triggers) / f"{action}-{p[0]}-{p[-1]}"


def triggered(p: tuple, triggers: str, **kw) -> dict:
    if _take(trigger(triggers, "kill", p)):
        os.kill(os.getpid(), signal.SIGKILL)  # the worker dies mid-task, as if killed or out of memory
    if _take(trigger(triggers, "fail", p)):
        raise ValueError(f"no codec for {p[0]} at r = {p[-1]} (a deterministic failure)")
    f = trigger(triggers, "interrupt", p)
    if f.exists():
        after = f.read_text().split("\n")  # "<folder>\n<n>": once the driver has kept n records there
        f.unlink()
        deadline = time.time() + 60
        while len(after) == 2 and len(list(Path(after[0]).glob("*.json"))) < int(after[1]) and time.time() < deadline:
            time.sleep(0.05)
        os.kill(os.getppid(), signal.SIGINT)  # Ctrl-C reaches the driver (the pool's workers ignore it)
        time.sleep(60)  # still running when the driver stops
    return compare_point(p, **kw)


def _take(f: Path) -> bool:
    try:
        f.unlink()
        return True
    except FileNotFoundError:
        return False
