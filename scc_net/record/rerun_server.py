"""The Rerun server's lifecycle: start it on 127.0.0.1, keep its page offline, never leave it running.

`WebServer` runs `rerun --serve-web` (a gRPC server plus Rerun's own page server, which opens no
browser) on a private port, behind a small HTTP front on the public port. The front serves Rerun's
page with the Google Fonts links stripped, a Content-Security-Policy that lets the page reach
only its own origin and the gRPC port on 127.0.0.1, and `hide_welcome_screen` in the URL (no examples
manifest fetched); so the viewer's update check and usage analytics are blocked in the browser.
Rerun's native process runs with CI=1, which turns its own analytics off.

A file is not handed to `rerun` on its command line: a server that loads a file keeps one core
busy for as long as it runs (measured: 100 % of a core idle, 0 % for an empty one). The file is
pushed into the empty server through the SDK instead (`push`).

The server dies with us: SIGTERM and SIGHUP end the commands that serve as Ctrl-C does
(`core.interrupt.signals_interrupt`), and on Linux the child also gets SIGTERM from the kernel if we die anyway.
"""
from __future__ import annotations

import http.client
import http.server
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from scc_net.core.interrupt import die_with_parent
from scc_net.core.ports import free_port

NO_ANALYTICS = {"CI": "1"}
NATIVE_GRPC_PORT = 9876  # where the native viewer and the SDK meet by default


def rerun_executable() -> str:
    """The native `rerun` binary shipped in the rerun-sdk wheel (not the Python wrapper script, whose
    death would leave the binary running)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise RuntimeError("the Rerun viewer executable was not found (install rerun-sdk)")
    return found


def _env() -> dict[str, str]:
    env = {**os.environ, **NO_ANALYTICS}
    env.pop("FORCE_RERUN_ANALYTICS", None)
    return env


def port_free(port: int) -> bool:
    """Whether a server could bind 127.0.0.1:port now."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers bind: TIME-WAIT is free
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def check_ports(**flags: int) -> None:
    """Raise ValueError naming the flag whose port (0: any free one) is taken or out of range.

    Called before anything slow, so that a taken port fails at once."""
    for flag, port in flags.items():
        if not 0 <= port <= 65535:
            raise ValueError(f"{flag} {port}: expected a port in 0..65535 (0: pick a free one)")
        if port and not port_free(port):
            raise ValueError(f"{flag} {port}: 127.0.0.1:{port} is in use (choose another, or 0 for a free one)")


def _wait_port(port: int, proc: subprocess.Popen | None, timeout: float) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the Rerun viewer exited with code {proc.returncode} before listening on {port}")
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"the Rerun viewer did not listen on 127.0.0.1:{port} within {timeout:.0f} s")


def grpc_url(grpc_port: int) -> str:
    return f"rerun+http://127.0.0.1:{grpc_port}/proxy"


def web_url(web_port: int, grpc_port: int) -> str:
    """The page to open: connected to the gRPC server, without the welcome screen (no examples fetched)."""
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy&hide_welcome_screen"


def _popen(cmd: list[str], tied: bool = True) -> subprocess.Popen:
    """Start a Rerun process in its own session; `tied`: it dies with us (Linux)."""
    return subprocess.Popen(cmd, env=_env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=die_with_parent if tied else None)


def stop(proc: subprocess.Popen | None, grace: float = 5.0) -> None:
    """End a viewer process we started (its whole session)."""
    if proc is None or proc.poll() is not None:
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            proc.send_signal(sig)
        try:
            proc.wait(grace)
            return
        except subprocess.TimeoutExpired:
            continue


_FONTS = re.compile(rb"<link[^>]*fonts\.(?:googleapis|gstatic)\.com[^>]*>", re.S)


def patch_index(html: bytes) -> bytes:
    """Rerun's index.html without its Google Fonts links (the page falls back to local fonts)."""
    return _FONTS.sub(b"", html)


def content_security_policy(grpc_port: int) -> str:
    """What the page may load and connect to: itself and the gRPC server on loopback, nothing else."""
    grpc = f"http://127.0.0.1:{grpc_port} http://localhost:{grpc_port}"
    return ("default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval'; "
            "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
            f"worker-src 'self' blob:; connect-src 'self' {grpc}; form-action 'none'; base-uri 'self'")


def _front(web_port: int, grpc_port: int) -> http.server.ThreadingHTTPServer:
    """The public page server, bound now: Rerun's page server's responses (from the port set as its
    `upstream` before serving), the index patched, a CSP on everything."""
    csp = content_security_policy(grpc_port)

    class Front(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            conn = http.client.HTTPConnection("127.0.0.1", self.server.upstream, timeout=30)
            try:
                conn.request("GET", self.path)
                r = conn.getresponse()
                body = r.read()
            except OSError:
                self.send_error(502, "the Rerun page server is gone")
                return
            finally:
                conn.close()
            if self.path.split("?")[0] in ("/", "/index.html"):
                body = patch_index(body)
            self.send_response(r.status)
            for k, v in r.getheaders():
                if k.lower() not in ("content-length", "transfer-encoding", "connection", "content-security-policy"):
                    self.send_header(k, v)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Content-Security-Policy", csp)
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a) -> None:
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", web_port), Front)
    srv.daemon_threads = True
    srv.upstream = 0
    return srv


class WebServer:
    """`rerun --serve-web` on 127.0.0.1 behind the offline front; `url` is the page. Ports 0: free ones.

    The server starts empty (an SDK streams into `grpc_url`, or `push` loads a file) and runs until
    `stop`, which a `with` block calls."""

    def __init__(self, web_port: int = 0, grpc_port: int = 0):
        check_ports(**{"--port": web_port, "--grpc-port": grpc_port})
        self.grpc_port = grpc_port or free_port()
        self._thread: threading.Thread | None = None
        self._front: http.server.ThreadingHTTPServer | None = _front(web_port, self.grpc_port)
        self.web_port = self._front.server_address[1]
        upstream = free_port()
        self.proc: subprocess.Popen | None = _popen(
            [rerun_executable(), "--serve-web", "--web-viewer-port", str(upstream), "--port", str(self.grpc_port),
             "--bind", "127.0.0.1"])
        try:
            _wait_port(self.grpc_port, self.proc, 30.0)
            _wait_port(upstream, self.proc, 30.0)
        except BaseException:
            self.stop()
            raise
        self._front.upstream = upstream
        self._thread = threading.Thread(target=self._front.serve_forever, name="rerun-front", daemon=True)
        self._thread.start()
        self.url = web_url(self.web_port, self.grpc_port)
        self.grpc_url = grpc_url(self.grpc_port)

    def push(self, rrd: Path | str, blueprint=None) -> None:
        """Load an .rrd into the server (its recording and properties, with the file's ids), with
        `blueprint` as the default layout (the file's own is not carried by the SDK's import)."""
        import rerun as rr
        from rerun.chunk import RrdReader

        stores = RrdReader(str(rrd)).recordings()
        if not stores:
            raise ValueError(f"{rrd}: no recording in the file")
        store = stores[0]
        rec = rr.RecordingStream(application_id=store.application_id, recording_id=store.recording_id)
        rec.connect_grpc(self.grpc_url, default_blueprint=blueprint)
        rec.log_file_from_path(rrd)
        rec.flush()
        rec.disconnect()  # waits for the file's importer to finish

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait(self) -> None:
        """Serve until the server exits or a KeyboardInterrupt (Ctrl-C, or SIGTERM/SIGHUP under
        `signals_interrupt`); then stop."""
        try:
            while self.running():
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        """End `rerun` and the front; safe to call twice."""
        stop(self.proc)
        self.proc = None
        if self._front is not None:
            if self._thread is not None:
                self._front.shutdown()
            self._front.server_close()
            self._front = None

    def __enter__(self) -> "WebServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def spawn_native(rrd: Path | None = None, grpc_port: int = NATIVE_GRPC_PORT) -> subprocess.Popen | None:
    """Start the native viewer, detached (it outlives us): on `rrd`, or listening on `grpc_port`
    (None when a viewer listens there already: the caller streams into it)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError("no display for the native Rerun viewer (DISPLAY/WAYLAND_DISPLAY unset); "
                           "use --web to serve the web viewer instead")
    cmd = [rerun_executable()]
    if rrd is not None:
        cmd.append(str(rrd))
    else:
        if not port_free(grpc_port):
            return None
        cmd += ["--port", str(grpc_port), "--expect-data-soon"]
    proc = _popen(cmd, tied=False)
    if rrd is None:
        _wait_port(grpc_port, proc, 30.0)
    return proc
