"""Start the emulator's services by forking them from one process that has already imported the stack.

Each service is `python -m services.<name> ARGS` (its module's `__main__`). Started as ten
separate interpreters, every one of them imports torch, scipy and python-control (about
4 s of CPU each on this 2-core machine), which made start-up most of a short run. Here
one helper process (`python -m scc_net.emulator.spawn`, the zygote) imports them once; each
service is a fork of it that runs its module as `__main__` with its own argv, in its own
session (the launcher signals its process group) and with stdout and stderr in its log
file. Forked pages are shared copy-on-write, so ten services also cost far less memory.

The zygote only imports: no Zenoh session or torch thread pool exists when it forks. It
reaps its children and reports each exit code to the launcher, and it exits when the
launcher closes its pipe (the services then watch the launcher themselves). Anyone can
still start a service by hand with `python -m services.X`.

Protocol, one JSON object per line: launcher -> zygote `{"module", "argv", "log", "cwd", "env"}`;
zygote -> launcher `{"pid": P}` for each request, then `{"exit": P, "code": C}` (C < 0: killed
by signal -C, as `subprocess.Popen.returncode`).
"""
from __future__ import annotations

import json
import os
import runpy
import selectors
import signal
import subprocess
import sys
import threading
from pathlib import Path

from scc_net.emulator.dataflow import SERVICES

# What the services import; the zygote loads these once before it forks.
PRELOAD = ("torch", "numpy", "scipy.linalg", "control", "zenoh", "scc_net.emulator.service", "scc_net.codecs.schemes",
           *(svc.module for svc in SERVICES))


class Zygote:
    """The launcher's handle on the zygote process: `start` forks a service, `code(pid)` is its exit code."""

    def __init__(self) -> None:
        # Its own session: a Ctrl-C in the terminal is the launcher's to handle; the zygote ends with its pipe.
        self._proc = subprocess.Popen([sys.executable, "-m", "scc_net.emulator.spawn"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True, bufsize=1, start_new_session=True)
        self._codes: dict[int, int] = {}
        self._pids: list[int] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self._proc.stdout:
            msg = json.loads(line)
            with self._cv:
                if "pid" in msg:
                    self._pids.append(msg["pid"])
                else:
                    self._codes[msg["exit"]] = msg["code"]
                self._cv.notify_all()
        with self._cv:  # the zygote is gone: nothing more will be started
            self._proc.wait()
            self._cv.notify_all()

    def start(self, module: str, argv: list[str], log: Path, env: dict[str, str]) -> int:
        """Fork `python -m module argv` in the launcher's cwd with environment env; its pid."""
        with self._cv:
            req = {"module": module, "argv": argv, "log": str(log), "cwd": os.getcwd(), "env": env}
            self._proc.stdin.write(json.dumps(req) + "\n")
            self._proc.stdin.flush()
            if not self._cv.wait_for(lambda: self._pids or self._proc.poll() is not None, timeout=120):
                raise RuntimeError("the service zygote did not answer within 120 s")
            if not self._pids:
                raise RuntimeError(f"the service zygote exited with code {self._proc.returncode}")
            return self._pids.pop(0)

    def code(self, pid: int) -> int | None:
        with self._cv:
            if pid in self._codes or self._proc.poll() is None:
                return self._codes.get(pid)
        try:  # the zygote is gone, and with it the exit codes of what it started
            os.kill(pid, 0)
            return None
        except ProcessLookupError:
            return 1  # ended, with an exit code nobody kept


_zygote: Zygote | None = None


def warm() -> Zygote:
    """The zygote, started now if it is not running, so its imports overlap the launcher's own."""
    global _zygote
    if _zygote is None or _zygote._proc.poll() is not None:
        _zygote = Zygote()
    return _zygote


class Service:
    """A forked service with the part of `subprocess.Popen` the launcher uses: pid, poll, returncode."""

    def __init__(self, cmd: list[str], log: Path, env: dict[str, str] | None = None):
        if cmd[1:2] != ["-m"]:
            raise ValueError(f"not a `python -m module` command: {cmd}")
        self._z = warm()
        self.pid = self._z.start(cmd[2], cmd[3:], log, {**os.environ, **(env or {})})

    def poll(self) -> int | None:
        return self._z.code(self.pid)

    @property
    def returncode(self) -> int | None:
        return self._z.code(self.pid)


# ---------------------------------------------------------------- the zygote itself


def _child(req: dict) -> None:
    """In the fork: new session, default signals, log file as stdout/stderr, then the module as `__main__`."""
    os.setsid()
    for sig in (signal.SIGCHLD, signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)
    signal.set_wakeup_fd(-1)
    fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1), os.dup2(fd, 2)
    os.close(fd)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    # As a fresh interpreter would: the launcher's PYTHONPATH now (a user's codec module), then the cwd (-m).
    extra = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    sys.path[:0] = [*extra, req["cwd"]]
    sys.stdin = open(0)
    sys.stdout = open(1, "w", buffering=1)
    sys.stderr = open(2, "w", buffering=1)
    sys.argv = [req["module"], *req["argv"]]
    code = run_main(req["module"])
    sys.stdout.flush(), sys.stderr.flush()
    os._exit(code)


def run_main(module: str) -> int:
    """Run an imported `module` as `__main__`, as `python -m module` would; its exit code."""
    # PRELOAD imported it under its own name; runpy would execute it beside that copy and warn, first thing in
    # every service's log, that it found it in sys.modules. `python -m` starts from a module not yet imported.
    sys.modules.pop(module, None)
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            return e.code or 0
        print(e.code, file=sys.stderr)  # sys.exit("why"): the interpreter prints the why, so must we
        return 1
    except BaseException:
        import traceback

        traceback.print_exc()
        return 1
    return 0


def _serve() -> None:
    import importlib

    out = os.fdopen(os.dup(1), "w")  # the protocol's own copy: whatever an import prints goes to stderr
    os.dup2(2, 1)
    for mod in PRELOAD:
        importlib.import_module(mod)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the launcher's to handle
    sel = selectors.DefaultSelector()
    sel.register(sys.stdin, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)
    while True:
        for key, _ in sel.select():
            if key.fileobj is sys.stdin:
                line = sys.stdin.readline()
                if not line:
                    return
                req = json.loads(line)
                pid = os.fork()
                if pid == 0:
                    sel.close()
                    for fd in (wake_r, wake_w, out.fileno()):  # the child holds no end of the launcher's pipes
                        os.close(fd)
                    _child(req)
                out.write(json.dumps({"pid": pid}) + "\n")
                out.flush()
            else:
                os.read(wake_r, 512)
                while True:
                    try:
                        pid, status = os.waitpid(-1, os.WNOHANG)
                    except ChildProcessError:
                        break
                    if pid == 0:
                        break
                    out.write(json.dumps({"exit": pid, "code": os.waitstatus_to_exitcode(status)}) + "\n")
                    out.flush()


if __name__ == "__main__":
    _serve()
