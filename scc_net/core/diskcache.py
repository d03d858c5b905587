"""A disk cache for deterministic set-up work (sdp-dpcm's SDP tables, PCA's fitting data).

Each emulator service builds its codec when it starts; sdp-dpcm solves 12 SDPs per sensor
and pca simulates 16 uncompressed episodes, seconds each on this machine, in every process
and every run. The results depend only on their arguments and on the code that computes
them, so they are stored under $XDG_CACHE_HOME/scc-net/ (default ~/.cache/scc-net/), keyed
by a hash of both: an edit to that code, or other arguments, is a new key, never a stale
answer. Writes are atomic (a temporary file, then a rename), so concurrent services and a
killed run leave either a whole entry or none; an unreadable entry is recomputed.
`SCC_NET_NO_CACHE=1` turns the cache off.
"""
from __future__ import annotations

import hashlib
import inspect
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from scc_net import __version__


def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "scc-net"


def cached_arrays(name: str, key: object, compute: Callable[[], list[np.ndarray]],
                  code: tuple[object, ...]) -> list[np.ndarray]:
    """compute() (a list of arrays), stored on disk under `name` and a hash of key, the version and the
    source of each module in `code` (those whose code the answer depends on)."""
    if os.environ.get("SCC_NET_NO_CACHE"):
        return compute()
    h = hashlib.sha256(repr((key, __version__)).encode())
    for obj in code:
        h.update(inspect.getsource(obj).encode())
    path = cache_dir() / f"{name}-{h.hexdigest()[:32]}.npz"
    try:
        with np.load(path, allow_pickle=False) as f:
            return [f[f"a{i}"] for i in range(len(f.files))]
    except (OSError, ValueError, KeyError):
        pass
    arrays = compute()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as tmp:
            np.savez(tmp, **{f"a{i}": a for i, a in enumerate(arrays)})
        os.replace(tmp.name, path)
    except OSError:
        pass  # a read-only home: no cache, same answer
    return arrays
