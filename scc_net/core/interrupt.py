"""SIGTERM and SIGHUP unwind as Ctrl-C does, for the commands that must clean up or say how to go on; a
child process that dies with its parent."""
from __future__ import annotations

import contextlib
import ctypes
import signal
import sys
import threading
from typing import Iterator


@contextlib.contextmanager
def signals_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP (a closed terminal) raise KeyboardInterrupt, as Ctrl-C does, so `finally`
    blocks stop the server; the previous handlers come back afterwards. Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    prev = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in prev.items():
            signal.signal(s, h)


_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """A `preexec_fn`, in the child before exec: the kernel sends it SIGTERM when the process that started it
    dies, so a killed parent leaves no child behind (Linux; elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
