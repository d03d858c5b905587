"""One executor for every study: the points of a sweep as tasks, on a local process pool or on Ray.

    LocalPool(jobs)          `--jobs N`: N worker processes on this machine (the default)
    RayExecutor(address)     `--ray [ADDRESS]`: Ray tasks on the cluster at ADDRESS (`auto`, `ray://host:port`,
                             `host:port`), or with no ADDRESS on a local instance started for this command

Both run `fn(item, **shared)` for every item, each in a worker process with `Needs.threads` threads (torch
and the BLAS libraries pinned, so that a task's floats do not depend on where it ran), and hand each result
back to the driver as it completes (`on_result`). What they add to a bare pool:

- **faults**: a worker that dies mid-task (killed, out of memory, its node lost) has its task run again, up
  to `retries` times; a task that raises stops the sweep with the point's name and its error, the traceback
  in a log file;
- **progress**: one bar over the points as they complete, counting the failures and the retries;
- **nothing leaves the machine unless asked**: everything this module starts has Ray's usage statistics
  off and its dashboard off (unless `--ray-dashboard`), and the local instance binds 127.0.0.1 only.

What a point is, and keeping the finished ones, is `scc_net.study.points`'s: a study calls
`points.run_points`, which submits here. A study never sees which executor ran its points: the same
items give the same results, bit for bit.
"""
from __future__ import annotations

import argparse
import datetime
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from tqdm import tqdm

RETRIES = 3  # a task whose worker dies is run at most 1 + RETRIES times
RAY_INSTALL = "pip install 'scc-net[ray]' (or pip install ray==2.60.0)"


@dataclass(frozen=True)
class Needs:
    """What one task needs: CPUs (a task counts this many against --jobs, and Ray schedules by it), memory
    in MiB (Ray schedules by it; a local pool does not check it) and the threads it runs with (torch and
    BLAS, pinned in the worker)."""

    cpus: float = 1.0
    memory_mb: int | None = None
    threads: int = 1


class SweepFailed(RuntimeError):
    """A point failed for good: its error, or its worker died more than the retries allow."""

    def __init__(self, message: str, label: str | None = None):
        super().__init__(message)
        self.label = label


# ---------------------------------------------------------------- the task, as a worker runs it


def run_task(fn: Callable, item: Any, shared: dict, threads: int) -> tuple:
    """("ok", fn(item, **shared)), or ("error", "Type: message", traceback) if it raised: in the worker, with
    `threads` threads for torch and the BLAS and OpenMP libraries."""
    from threadpoolctl import threadpool_limits

    try:
        with threadpool_limits(limits=threads):
            if "torch" in sys.modules:
                sys.modules["torch"].set_num_threads(threads)
            return "ok", fn(item, **shared)
    except Exception as e:  # noqa: BLE001 - the driver names the point and stops; KeyboardInterrupt passes
        return "error", f"{type(e).__name__}: {e}", traceback.format_exc()


def run_task_pickled(fn: Callable, item: Any, shared_blob: bytes, threads: int) -> tuple:
    """run_task with the shared arguments as pickle bytes (a Ray task's: Ray's own deserialisation would hand
    the task read-only numpy arrays, where a pool's task has its own copies)."""
    import pickle

    return run_task(fn, item, pickle.loads(shared_blob), threads)


def _exit_reason(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"killed by {name}" + (" (killed, or out of memory)" if -code == signal.SIGKILL else "")
    return f"exit code {code}"


# ---------------------------------------------------------------- the executors


class Executor:
    """The loop every executor shares: submit, collect, retry a task whose worker died, stop on a task's
    error or on Ctrl-C. A backend provides _start, _submit, _events and _stop."""

    name = "executor"

    def __init__(self, retries: int = RETRIES):
        self.retries = retries
        self.stats: dict[str, float] = {}

    def run(self, fn: Callable, items: Sequence, shared: dict | None = None, needs: Needs = Needs(), *,
            on_result: Callable[[int, Any], None] = lambda i, r: None, labels: Sequence[str] | None = None,
            desc: str = "sweep", progress: bool = True, log: Path | None = None, total: int | None = None,
            initial: int = 0) -> None:
        """Run fn(items[i], **shared) for every i; on_result(i, result) in this process as each completes.
        Raises SweepFailed (after stopping the others) when a task raises or its worker died too often;
        KeyboardInterrupt stops the workers and passes. `total`/`initial`: the bar's count, for points that
        were done before this call."""
        labels = list(labels) if labels is not None else [str(it) for it in items]
        shared = shared or {}
        deaths = [0] * len(items)
        failed = retried = 0
        t0 = time.perf_counter()
        bar = tqdm(total=len(items) if total is None else total, initial=initial, desc=desc, unit="point",
                   file=sys.stderr, disable=not progress, dynamic_ncols=True)
        try:
            if items:
                self._start(fn, shared, needs)
            for i, item in enumerate(items):
                self._submit(i, item)
            left = len(items)
            while left:
                for kind, i, value in self._events(1.0):
                    bar.set_postfix_str(f"failed {failed}, retried {retried}", refresh=False)
                    if kind == "died":
                        failed += 1
                        deaths[i] += 1
                        _log(log, f"{labels[i]}: worker died ({value}), try {deaths[i]} of {1 + self.retries}")
                        if deaths[i] > self.retries:
                            raise SweepFailed(f"{labels[i]}: its worker died {deaths[i]} times (last: {value})",
                                              labels[i])
                        retried += 1
                        bar.set_postfix_str(f"failed {failed}, retried {retried}")
                        self._submit(i, items[i])
                    elif value[0] == "ok":
                        on_result(i, value[1])
                        left -= 1
                        bar.update()
                    else:
                        failed += 1
                        _log(log, f"{labels[i]}: {value[1]}\n{value[2]}")
                        where = f" (traceback in {log})" if log else f"\n{value[2]}"
                        raise SweepFailed(f"{labels[i]} failed: {value[1]}{where}", labels[i])
        finally:
            if items:
                self._stop()
            bar.close()
            self.stats = {"tasks": len(items), "failed": failed, "retried": retried,
                          "seconds": time.perf_counter() - t0}

    # a backend's part
    def _start(self, fn: Callable, shared: dict, needs: Needs) -> None:
        raise NotImplementedError

    def _submit(self, i: int, item: Any) -> None:
        raise NotImplementedError

    def _events(self, timeout: float) -> list[tuple[str, int, Any]]:
        """("done", i, run_task's tuple) or ("died", i, why), waiting up to `timeout` s for the first."""
        raise NotImplementedError

    def _stop(self) -> None:
        raise NotImplementedError


def _log(log: Path | None, text: str) -> None:
    if log is None:
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"{datetime.datetime.now().isoformat(timespec='seconds')} {text.rstrip()}\n")


def _pool_worker(conn: mpc.Connection) -> None:
    """A local pool's worker: the task's function and shared arguments once, then items until None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the driver, which stops the workers
    for sig in (signal.SIGTERM, signal.SIGHUP):  # the driver's stop: end quietly (a fork inherits its handlers)
        signal.signal(sig, signal.SIG_DFL)
    fn, shared, threads = conn.recv()
    while (msg := conn.recv()) is not None:
        i, item = msg
        out = run_task(fn, item, shared, threads)
        try:
            conn.send((i, out))
        except Exception as e:  # noqa: BLE001 - a result that does not pickle is the task's error
            conn.send((i, ("error", f"its result does not pickle: {type(e).__name__}: {e}", traceback.format_exc())))


class LocalPool(Executor):
    """`--jobs N`: N worker processes here (N / Needs.cpus of them for tasks of several CPUs), one task each
    at a time, in the order submitted. A worker that dies is replaced and its task submitted again."""

    name = "local pool"

    def __init__(self, jobs: int = 2, retries: int = RETRIES):
        super().__init__(retries)
        if jobs < 1:
            raise ValueError(f"--jobs: expected at least 1, got {jobs}")
        self.jobs = jobs

    def _start(self, fn: Callable, shared: dict, needs: Needs) -> None:
        self._init = (fn, shared, needs.threads)
        self._ctx = mp.get_context()
        self._workers: list[list] = []  # [process, connection, index of its task or None]
        self._queue: list[tuple[int, Any]] = []
        for _ in range(max(1, int(self.jobs // max(needs.cpus, 1e-9)))):
            self._spawn()

    def _spawn(self) -> list:
        parent, child = self._ctx.Pipe()
        p = self._ctx.Process(target=_pool_worker, args=(child,), daemon=True)
        p.start()
        child.close()
        parent.send(self._init)
        w = [p, parent, None]
        self._workers.append(w)
        return w

    def _submit(self, i: int, item: Any) -> None:
        self._queue.append((i, item))
        self._dispatch()

    def _dispatch(self) -> None:
        for _ in range(10):
            for w in list(self._workers):
                if w[2] is None and self._queue:
                    i, item = self._queue.pop(0)
                    try:
                        w[1].send((i, item))
                        w[2] = i
                    except OSError:  # it died idle, right after its last result: replace it, the item not yet run
                        self._queue.insert(0, (i, item))
                        w[0].join(1)
                        w[1].close()
                        self._workers.remove(w)
                        self._spawn()
                        break
            else:
                return
        raise RuntimeError("the local pool's new workers keep dying before they start a task")

    def _events(self, timeout: float) -> list[tuple[str, int, Any]]:
        busy = [w for w in self._workers if w[2] is not None]
        if not busy:
            return []
        ready = set(mpc.wait([w[1] for w in busy] + [w[0].sentinel for w in busy], timeout))
        out = []
        for w in busy:
            p, conn, i = w
            if conn in ready or p.sentinel in ready:
                try:
                    if conn.poll():
                        j, value = conn.recv()
                        out.append(("done", j, value))
                        w[2] = None
                        continue
                except (EOFError, OSError):
                    pass
                if p.is_alive() and p.sentinel not in ready:
                    continue
                p.join(1)
                out.append(("died", i, _exit_reason(p.exitcode)))
                conn.close()
                self._workers.remove(w)
                self._spawn()
        self._dispatch()
        return out

    def _stop(self) -> None:
        for p, conn, i in self._workers:
            try:
                if i is None:
                    conn.send(None)
            except OSError:
                pass
        deadline = time.monotonic() + 5
        for p, conn, i in self._workers:
            if i is not None:
                p.terminate()  # a task still running: stopped (Ctrl-C, or another point failed)
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join()
            conn.close()
        self._workers = []


# ---------------------------------------------------------------- Ray


def import_ray():
    """ray, imported with usage statistics off and (for a local instance) loopback-only addresses; one line
    saying how to install it if it is not."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"  # Ray reports usage to an outside server unless this is 0
    # Left to itself Ray finds its node address by routing toward a public DNS address and binds every
    # server on all interfaces. With this (Ray's switch for single-machine use on macOS and Windows) a
    # node started here takes 127.0.0.1 and binds there (tests/test_sweep.py checks it).
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError:
        raise RuntimeError(f"--ray: Ray is not installed: {RAY_INSTALL}") from None
    return ray


def source_checkout() -> Path | None:
    """The folder holding scc_net/ and pyproject.toml when scc_net runs from a source checkout."""
    root = Path(__file__).resolve().parents[2]
    return root if (root / "pyproject.toml").is_file() and (root / "scc_net").is_dir() else None


WORKING_DIR_EXCLUDES = [".git", ".venv", "recordings", "shared", "docs", "bench", "tests", "**/__pycache__",
                        "*.mcap"]


class RayExecutor(Executor):
    """`--ray [ADDRESS]`: the tasks as Ray tasks. address None starts a local instance (num_cpus CPUs, on
    127.0.0.1 only, dashboard off unless `dashboard`), said on the terminal, stopped when this process ends;
    a process that is already connected (ray.init before) keeps its connection. `code`: how the workers get
    scc_net: "ship" uploads this source checkout as Ray's working_dir, "installed" uses the scc_net each
    node has (a shared folder or the same pip install), "auto" ships when connecting to a cluster from a
    checkout. Each task asks Ray for Needs.cpus CPUs and Needs.memory_mb; Ray's own retries are off (this
    executor retries, and counts them)."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, dashboard: bool = False,
                 code: str = "auto", retries: int = RETRIES, quiet: bool = False):
        super().__init__(retries)
        self.ray = import_ray()
        self.address, self.num_cpus, self.dashboard, self.code, self.quiet = address, num_cpus, dashboard, code, quiet
        self._refs: dict[Any, int] = {}

    def runtime_env(self) -> dict | None:
        ship = self.code == "ship" or (self.code == "auto" and self.address is not None)
        root = source_checkout()
        if not ship:
            return None
        if root is None:
            if self.code == "ship":
                raise RuntimeError("--ray-code ship: scc_net is not running from a source checkout; install it on "
                                   "every node and use --ray-code installed")
            return None
        return {"working_dir": str(root), "excludes": WORKING_DIR_EXCLUDES}

    def connect(self) -> None:
        ray = self.ray
        if ray.is_initialized():
            return
        if self.address is None:
            ray.init(address="local", num_cpus=self.num_cpus, include_dashboard=self.dashboard,
                     logging_level="WARNING")
            cpus = int(ray.cluster_resources().get("CPU", 0))
            gcs = ray.get_runtime_context().gcs_address
            self._say(f"--ray: started a local Ray instance for this command ({cpus} CPUs, at {gcs}, dashboard "
                      f"{'on' if self.dashboard else 'off'}); --ray ADDRESS uses a running cluster instead")
        else:
            env = self.runtime_env()
            try:
                ray.init(address=self.address, runtime_env=env, logging_level="WARNING")
            except (ConnectionError, RuntimeError, ValueError, ray.exceptions.RayError) as e:
                last = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
                raise RuntimeError(f"--ray {self.address}: cannot connect: {last[-1] if last else type(e).__name__}"
                                   [:600]) from None
            nodes = [n for n in ray.nodes() if n.get("Alive")]
            cpus = int(ray.cluster_resources().get("CPU", 0))
            how = f"shipping {source_checkout()} as working_dir" if env else "using the scc_net installed there"
            self._say(f"--ray: connected to the Ray cluster at {self.address}: {len(nodes)} nodes, {cpus} CPUs; {how}")

    def _say(self, text: str) -> None:
        if not self.quiet:
            print(f"scc-net: {text}", file=sys.stderr, flush=True)

    def _start(self, fn: Callable, shared: dict, needs: Needs) -> None:
        self.connect()
        ray = self.ray
        opts: dict[str, Any] = {"num_cpus": needs.cpus, "max_retries": 0, "retry_exceptions": False}
        if needs.memory_mb:
            opts["memory"] = int(needs.memory_mb) * 2**20
        self._remote = ray.remote(run_task_pickled).options(**opts)
        self._fn, self._threads = fn, needs.threads
        import pickle

        self._shared = ray.put(pickle.dumps(shared))  # once into the object store, not once per task
        self._refs: dict[Any, int] = {}

    def _submit(self, i: int, item: Any) -> None:
        self._refs[self._remote.remote(self._fn, item, self._shared, self._threads)] = i

    def _events(self, timeout: float) -> list[tuple[str, int, Any]]:
        ray, exc = self.ray, self.ray.exceptions
        if not self._refs:
            return []
        ready, rest = ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        if ready and rest:
            more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
            ready += more
        out = []
        for ref in ready:
            i = self._refs.pop(ref)
            try:
                out.append(("done", i, ray.get(ref)))
            except exc.RayTaskError as e:  # not the task's own error (run_task returns those): e.g. it did not
                # unpickle on the worker, or a KeyboardInterrupt there
                cause = getattr(e, "cause", None)
                if isinstance(cause, KeyboardInterrupt):
                    out.append(("died", i, "interrupted"))
                else:
                    msg = f"{type(cause).__name__}: {cause}" if cause is not None else str(e).splitlines()[0]
                    out.append(("done", i, ("error", msg, str(e))))
            except (exc.TaskUnschedulableError, exc.RuntimeEnvSetupError) as e:  # would fail again
                out.append(("done", i, ("error", f"{type(e).__name__}: {str(e).splitlines()[0]}", str(e))))
            except exc.RayError as e:  # the worker or its node died, an object was lost: run it again
                first = str(e).strip().splitlines()[0] if str(e).strip() else ""
                out.append(("died", i, f"{type(e).__name__}: {first}"[:300]))
        return out

    def _stop(self) -> None:
        for ref in list(self._refs):
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already finished, or the cluster is gone
                pass
        self._refs = {}


# ---------------------------------------------------------------- the command line


def ray_address(text: str) -> str:
    """--ray's ADDRESS: auto, ray://host:port, host:port, or local (the local instance, as --ray alone). Anything
    else is refused: an optional value takes the next word, so `reproduce --ray compression` would read the
    study's name as the address."""
    host, _, port = text.rpartition(":")
    if text in ("auto", "local") or text.startswith("ray://") or (host and port.isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is not a cluster address (auto, ray://host:port, host:port); for a "
                                     "local instance put --ray after the study's name, or write --ray=local")


def add_executor_args(p: argparse.ArgumentParser) -> None:
    """--ray [ADDRESS], --ray-code, --ray-dashboard and --resume (a study's parser has --jobs already)."""
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS", type=ray_address,
                   help="run the points as Ray tasks on the cluster at ADDRESS (auto, ray://host:port, host:port), "
                        "or with no ADDRESS (or local) on a local Ray instance of --jobs CPUs started for this command "
                        "(loopback only); needs " + RAY_INSTALL.split(" (")[0].removeprefix("pip install "))
    p.add_argument("--ray-code", choices=("auto", "ship", "installed"), default="auto",
                   help="how Ray workers get scc_net: ship this checkout as Ray's working_dir, or the scc_net "
                        "installed on each node (a shared folder); auto ships to a cluster (default: %(default)s)")
    p.add_argument("--ray-dashboard", action="store_true", help="start the local Ray instance's dashboard (off "
                                                                "by default)")
    p.add_argument("--resume", action="store_true",
                   help="skip the points already finished in <out>/points/ with the same code and model files")


def executor_from_args(args: argparse.Namespace) -> Executor:
    """LocalPool(--jobs), or RayExecutor for --ray (checked here: without Ray it fails in one line)."""
    if getattr(args, "ray", None) is None:
        return LocalPool(args.jobs)
    return RayExecutor(None if args.ray == "local" else args.ray, num_cpus=args.jobs, dashboard=args.ray_dashboard,
                       code=args.ray_code)


def resume_command(argv: Sequence[str] | None = None) -> str:
    """This command line with --resume: what to run to finish a stopped sweep."""
    argv = list(sys.argv if argv is None else argv)
    prog = Path(argv[0]).name if argv else "scc-net"
    head = ["scc-net"] if prog in ("scc-net", "__main__.py", "-m") else [sys.executable, argv[0]]
    rest = [a for a in argv[1:] if a != "--resume"]
    import shlex
    return shlex.join(head + rest + ["--resume"])


# ---------------------------------------------------------------- keeping Ray on this machine (tests, bench)


def loopback_namespace(argv: Sequence[str]) -> list[str] | None:
    """argv run in a network namespace of its own with only loopback up (`unshare -rn`, as a user or root),
    or None where this kernel or user cannot make one."""
    unshare = shutil.which("unshare")
    if unshare is None or shutil.which("ip") is None:
        return None
    for flags in (["-rn"], ["-n"]):  # -n alone: root where user namespaces are off
        cmd = [unshare, *flags, "sh", "-c", 'ip link set lo up && exec "$@"', "sh"]
        try:
            subprocess.run(cmd + ["true"], check=True, capture_output=True, timeout=20)
        except (OSError, subprocess.SubprocessError):
            continue
        return cmd + list(argv)
    return None


def listening_sockets() -> list[tuple[str, str, int]]:
    """(protocol, address, port) of every listening TCP socket and bound UDP socket of this process's network
    namespace (from /proc/net)."""
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            local, state = f[1], f[3]
            if proto.startswith("tcp") and state != "0A":  # LISTEN
                continue
            if proto.startswith("udp") and state != "07":  # unconnected, bound
                continue
            hexaddr, hexport = local.split(":")
            raw = bytes.fromhex(hexaddr)
            if len(raw) == 4:
                addr = socket.inet_ntop(socket.AF_INET, raw[::-1])
            else:  # four little-endian 32-bit words
                addr = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
            out.append((proto, addr, int(hexport, 16)))
    return out


def off_loopback(sockets: list[tuple[str, str, int]]) -> list[tuple[str, str, int]]:
    """Those not bound to a loopback address (0.0.0.0 and :: count as off loopback)."""
    import ipaddress

    def loop(a: str) -> bool:
        ip = ipaddress.ip_address(a)
        return ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)

    return [s for s in sockets if not loop(s[1])]
