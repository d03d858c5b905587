"""A sweep's finished points, kept in its output folder as they complete, so a stopped sweep resumes.

`run_points(study, points, fn, shared, out, executor)` runs fn(point, **shared) for every point on an
executor (`scc_net.study.executor`) and returns the results in the points' order. Each result is written
as it completes to

    <out>/points/<study>/<label>-<key>.json

where key hashes the study, fn, the point and `shared` (the scenario, episodes, seed, models folder: every
argument's value). The record also holds what says whether it still holds:

- `code`: a hash of scc_net's source (every .py and preset) and of the versions of Python, numpy, scipy
  and torch, so any edit to the code, committed or not, is another code (`revision`, the git commit, is
  there for people);
- `deps`: the SHA-256 of every file under the watched folders (the models folder) that the point opened
  while it ran: a retrained model invalidates the points that read it and no other.

`resume=True` takes a point from disk when its record has this code and every file it read is unchanged,
and runs the rest. Every result, fresh or resumed, passes through the same encoding (JSON with numpy arrays
and tuples tagged, floats as Python writes them: exact), so a resumed sweep's results are the uninterrupted
one's, bit for bit. Ctrl-C keeps what finished and says how to resume; a point that fails names itself.
"""
from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import os
import platform
import re
import resource
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from scc_net.core.interrupt import signals_interrupt
from scc_net.study.executor import Executor, LocalPool, Needs, SweepFailed, resume_command

PACKAGE = Path(__file__).resolve().parents[1]
FORMAT = "scc-net-point/1"
# An evaluation point: one core, one thread; its worker peaks under 0.5 GiB at the studies' default episodes
# (docs/sweeps.md, memory per task); Ray schedules by the 1 GiB asked, a Ray worker's own share included.
EVALUATION = Needs(cpus=1, memory_mb=1024, threads=1)


# ---------------------------------------------------------------- an exact encoding of results


def encode(x: Any) -> Any:
    """x as JSON-able data that `decode` turns back into an equal object of the same types, bit for bit:
    dicts, lists, tuples, str, int, float, bool, None, bytes, numpy arrays and scalars, Paths."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, int) and not isinstance(x, np.integer):
        return x
    if isinstance(x, float) and not isinstance(x, np.floating):
        return x  # json writes repr(x): exact, NaN and ±Infinity included
    if isinstance(x, np.ndarray):
        if x.dtype.hasobject:
            raise TypeError("a numpy array of objects does not encode")
        return {"__t__": "nd", "dtype": x.dtype.str, "shape": list(x.shape),
                "b64": base64.b64encode(np.ascontiguousarray(x).tobytes()).decode()}
    if isinstance(x, np.generic):
        return {"__t__": "np", "dtype": x.dtype.str, "b64": base64.b64encode(x.tobytes()).decode()}
    if isinstance(x, tuple):
        return {"__t__": "tuple", "v": [encode(v) for v in x]}
    if isinstance(x, list):
        return [encode(v) for v in x]
    if isinstance(x, dict):
        if all(isinstance(k, str) for k in x) and "__t__" not in x:
            return {k: encode(v) for k, v in x.items()}
        return {"__t__": "dict", "items": [[encode(k), encode(v)] for k, v in x.items()]}
    if isinstance(x, Path):
        return {"__t__": "path", "v": str(x)}
    if isinstance(x, bytes):  # e.g. a trained checkpoint a training task hands back to the driver
        return {"__t__": "bytes", "b64": base64.b64encode(x).decode()}
    raise TypeError(f"a point's result holds a {type(x).__name__}, which the point store does not encode")


def decode(x: Any) -> Any:
    if isinstance(x, list):
        return [decode(v) for v in x]
    if not isinstance(x, dict):
        return x
    t = x.get("__t__")
    if t is None:
        return {k: decode(v) for k, v in x.items()}
    if t == "nd":
        return np.frombuffer(base64.b64decode(x["b64"]), dtype=np.dtype(x["dtype"])).reshape(x["shape"]).copy()
    if t == "np":
        return np.frombuffer(base64.b64decode(x["b64"]), dtype=np.dtype(x["dtype"]))[0]
    if t == "tuple":
        return tuple(decode(v) for v in x["v"])
    if t == "dict":
        return {decode(k): decode(v) for k, v in x["items"]}
    if t == "path":
        return Path(x["v"])
    if t == "bytes":
        return base64.b64decode(x["b64"])
    raise ValueError(f"unknown tag {t!r} in a point record")


def fingerprint(x: Any) -> str:
    """A hash of x's value (dataclasses by field, arrays by dtype, shape and bytes, dicts in key order of their
    reprs), the same in every process: part of a point's key."""
    h = hashlib.sha256()

    def walk(v: Any) -> None:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            h.update(f"<{type(v).__module__}.{type(v).__qualname__}>".encode())
            for f in dataclasses.fields(v):
                h.update(f.name.encode())
                walk(getattr(v, f.name))
        elif isinstance(v, np.ndarray):
            h.update(f"<nd {v.dtype.str} {v.shape}>".encode())
            h.update(np.ascontiguousarray(v).tobytes())
        elif isinstance(v, dict):
            h.update(b"<dict>")
            for k in sorted(v, key=repr):
                walk(k)
                walk(v[k])
        elif isinstance(v, (list, tuple)):
            h.update(f"<{type(v).__name__} {len(v)}>".encode())
            for a in v:
                walk(a)
        elif isinstance(v, (set, frozenset)):
            h.update(b"<set>")
            for a in sorted(v, key=repr):
                walk(a)
        elif callable(v) and hasattr(v, "__qualname__"):
            h.update(f"<fn {getattr(v, '__module__', '?')}.{v.__qualname__}>".encode())
        else:
            h.update(f"<{type(v).__name__} {v!r}>".encode())

    walk(x)
    return h.hexdigest()


# ---------------------------------------------------------------- what a point was computed with


_CODE: str | None = None


def code_id() -> str:
    """A hash of scc_net's source (*.py and the presets) and of the versions of the libraries whose floats
    a point's numbers are: equal where the code is."""
    global _CODE
    if _CODE is None:
        h = hashlib.sha256()
        files = sorted(p for pat in ("**/*.py", "core/presets/*.toml") for p in PACKAGE.glob(pat)
                       if "__pycache__" not in p.parts)
        for p in files:
            h.update(p.relative_to(PACKAGE).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
        import scipy
        import torch
        h.update(f"python {platform.python_version()} numpy {np.__version__} scipy {scipy.__version__} "
                 f"torch {torch.__version__}".encode())
        _CODE = h.hexdigest()[:32]
    return _CODE


def revision() -> str | None:
    """The git commit this scc_net is at (with +dirty for uncommitted changes), for the record."""
    from scc_net.core.provenance import git_state

    head, dirty = git_state(PACKAGE)
    return None if head is None else head + ("+dirty" if dirty else "")


def resolve_root(root: Path | str | None) -> Path:
    """A watched folder; None is the shipped models (wherever this process's scc_net is)."""
    if root is None:
        from scc_net.codecs.models import DEFAULT_MODELS
        return DEFAULT_MODELS
    return Path(root)


_OPENED: list | None = None
_HOOKED = False


def _audit(event: str, args: tuple) -> None:
    if event == "open" and _OPENED is not None and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(args[0])


_HASHES: dict[tuple, str] = {}


def file_sha256(path: Path) -> str | None:
    try:
        st = path.stat()
    except OSError:
        return None
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _HASHES[key] = h.hexdigest()
    return _HASHES[key]


def _under(path: Path, roots: list[Path]) -> tuple[int, str] | None:
    """(which root, the path relative to it) for a path inside a watched folder (as named, or symlinks
    resolved), else None."""
    for k, root in enumerate(roots):
        for a, b in ((os.path.abspath(path), os.path.abspath(root)), (os.path.realpath(path), os.path.realpath(root))):
            if a.startswith(b.rstrip(os.sep) + os.sep):
                return k, os.path.relpath(a, b)
    return None


def _node() -> str:
    """This host's name, and on a Ray worker its node's address."""
    if "ray" in sys.modules:
        try:
            return f"{socket.gethostname()} ({sys.modules['ray'].util.get_node_ip_address()})"
        except Exception:  # noqa: BLE001 - not a Ray worker after all
            pass
    return socket.gethostname()


def recorded_point(point: Any, fn: Callable, shared: dict, watch: Sequence[Path | str | None]) -> dict:
    """In the worker: fn(point, **shared), encoded, with the files it opened under the watched folders and
    their hashes, this worker's code, host and time."""
    global _OPENED, _HOOKED
    if not _HOOKED:
        sys.addaudithook(_audit)
        _HOOKED = True
    roots = [resolve_root(w) for w in watch]
    t0 = time.perf_counter()
    _OPENED = []
    try:
        value = fn(point, **shared)
        opened = _OPENED
    finally:
        _OPENED = None
    seconds = time.perf_counter() - t0
    deps: dict[tuple[int, str], str] = {}
    for raw in opened:
        hit = _under(Path(os.fsdecode(raw)), roots)
        if hit is not None and hit not in deps:
            sha = file_sha256(roots[hit[0]] / hit[1])
            if sha is not None:
                deps[hit] = sha
    return {"result": json.dumps(encode(value)), "deps": [[k, rel, sha] for (k, rel), sha in sorted(deps.items())],
            "code": code_id(), "host": _node(), "pid": os.getpid(), "seconds": seconds,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


# ---------------------------------------------------------------- the store


def default_label(point: Any) -> str:
    if isinstance(point, (tuple, list)):
        return "/".join(str(v) for v in point if v is not None)
    return str(point)


class PointStore:
    """<out>/points/<study>/: one JSON record per finished point, written atomically."""

    def __init__(self, folder: Path):
        self.dir = folder

    def path(self, label: str, key: str) -> Path:
        return self.dir / f"{re.sub(r'[^A-Za-z0-9.=+-]+', '_', label)[:80]}-{key[:16]}.json"

    def load(self, label: str, key: str) -> dict | None:
        try:
            rec = json.loads(self.path(label, key).read_text())
        except (OSError, ValueError):
            return None
        return rec if rec.get("format") == FORMAT and rec.get("key") == key else None

    def save(self, label: str, key: str, record: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.path(label, key)
        with tempfile.NamedTemporaryFile("w", dir=self.dir, suffix=".tmp", delete=False) as tmp:
            tmp.write(json.dumps(record, indent=1) + "\n")
        os.replace(tmp.name, path)

    def labels(self) -> list[str]:
        return sorted(p.name for p in self.dir.glob("*.json")) if self.dir.is_dir() else []


def still_holds(rec: dict, code: str) -> bool:
    """A record computed by this code whose every file read is unchanged."""
    if rec.get("code") != code:
        return False
    roots = rec.get("roots", [])
    for k, rel, sha in rec.get("deps", []):
        if k >= len(roots) or file_sha256(resolve_root(roots[k]) / rel) != sha:
            return False
    return True


def run_points(study: str, points: Sequence, fn: Callable, shared: dict, out: Path,
               executor: Executor | int = 2, *, resume: bool = False, progress: bool = True,
               watch: Sequence[Path | str | None] = (None,), needs: Needs = EVALUATION, desc: str | None = None,
               label: Callable[[Any], str] = default_label) -> list:
    """fn(p, **shared) for every point p, on `executor` (an Executor, or a number of local processes), each
    kept in <out>/points/<study>/ as it completes; the results in the points' order. `watch`: the folders
    whose files a point reads count in its record (None: the shipped models). fn must be importable by name
    (a module's function) and return what `encode` takes."""
    ex = executor if isinstance(executor, Executor) else LocalPool(int(executor))
    store = PointStore(Path(out) / "points" / study)
    log = store.dir / "sweep.log"
    fn_name = f"{fn.__module__}.{fn.__qualname__}"
    params = fingerprint(shared)
    code, rev = code_id(), revision()
    roots = [None if w is None else str(w) for w in watch]
    labels = [label(p) for p in points]
    keys = [hashlib.sha256(json.dumps([FORMAT, study, fn_name, encode(p), params]).encode()).hexdigest()
            for p in points]
    results: list[Any] = [None] * len(points)
    todo: list[int] = []
    kept = 0
    for i in range(len(points)):
        rec = store.load(labels[i], keys[i])
        if rec is not None and still_holds(rec, code):
            if resume:
                results[i] = decode(rec["result"])
                continue
            kept += 1
        todo.append(i)
    done_before = len(points) - len(todo)
    if resume:
        _say(f"--resume: {done_before} of {len(points)} points already in {store.dir}, running the other {len(todo)}")
    elif kept:
        _say(f"{kept} of these points are already in {store.dir} (--resume would take them): running them again")

    finished = [done_before]

    def on_result(j: int, rep: dict) -> None:
        i = todo[j]
        if rep["code"] != code:
            raise SweepFailed(f"{labels[i]}: the worker on {rep['host']} runs other scc_net code or libraries than "
                              "this command (code " + rep["code"] + " against " + code + "): --ray-code ship, or the "
                              "same install on every node", labels[i])
        result = json.loads(rep["result"])
        store.save(labels[i], keys[i], {
            "format": FORMAT, "key": keys[i], "study": study, "label": labels[i], "fn": fn_name,
            "point": encode(points[i]), "code": code, "revision": rev, "roots": roots, "deps": rep["deps"],
            "host": rep["host"], "seconds": rep["seconds"], "max_rss_mb": rep["max_rss_mb"], "result": result})
        results[i] = decode(result)
        finished[0] += 1

    try:
        with signals_interrupt():  # SIGTERM and SIGHUP too: keep what finished and say how to go on
            ex.run(recorded_point, [points[i] for i in todo], {"fn": fn, "shared": shared, "watch": list(watch)}, needs,
                   on_result=on_result, labels=[labels[i] for i in todo], desc=desc or study, progress=progress,
                   log=log, total=len(points), initial=done_before)
    except SweepFailed as e:
        raise SweepFailed(f"{e}; the {finished[0]} finished points of {len(points)} are kept in {store.dir}: fix it "
                          f"and finish with --resume", e.label) from None
    except KeyboardInterrupt:
        _say(f"stopped: {finished[0]} of {len(points)} points finished, kept in {store.dir}; to finish the others: "
             f"{resume_command()}")
        raise
    return results


def _say(text: str) -> None:
    print(f"scc-net: {text}", file=sys.stderr, flush=True)
