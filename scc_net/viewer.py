"""Rerun views of a run: convert an MCAP recording to .rrd, stream a running emulation, `scc-net view`.

One set of entities and one blueprint serve both the offline conversion (`to_rerun`, bulk
`send_columns`) and the live stream (`LiveView`, one row per slot); both go through `_log`.

Entities (timelines `slot`, a sequence, and `time`, slot x dt as a duration):

    plane/{ctl,unctl}/{true,estimate,desired}   LineStrips2D, one segment per slot (p_{t-1} -> p_t);
                                                the plane view shows them from slot 0 to the cursor
    plane/{ctl,unctl}/now                       Points2D: true, estimate, desired at the cursor
    bits/granted/<s>, bits/admitted/<s>         Scalars: bits granted (r x n_z; 64 n_y for uc) and
                                                let onto the link, per slot and sensor
    queue/V                                     Scalars: the rate agent's virtual queue
    cost/lqr                                    Scalars: J_t = e'Qe + u'Ru of the controlled vehicle
    error/est                                   Scalars: ||x - x_hat||^2 / 8
    noise/<s>                                   Scalars 0 good / 1 bad, and StateChange "good"/"bad"

Spawned Rerun processes run with CI=1, which turns Rerun's usage analytics off (re_analytics skips
its pipeline when CI is set; unlike `rerun analytics disable` it changes no user config).
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

APP_ID = "scc-net"
VEHICLES = ("ctl", "unctl")
KINDS = ("true", "estimate", "desired")
_POS = {"ctl": slice(0, 2), "unctl": slice(4, 6)}  # px, py in the 8-d state
COLORS = {  # (vehicle, kind) -> RGB
    ("ctl", "true"): (31, 119, 180), ("ctl", "estimate"): (255, 127, 14), ("ctl", "desired"): (148, 103, 189),
    ("unctl", "true"): (44, 160, 44), ("unctl", "estimate"): (214, 39, 40), ("unctl", "desired"): (140, 86, 75),
}
WIDTH = {"true": 2.0, "estimate": 1.5, "desired": 1.5}  # UI points
BITS_WINDOW = 60  # slots shown in the bits plot (time-sharing alternates r slot by slot)
SENSOR_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                 (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
NOISE_COLORS = {"good": (90, 170, 90), "bad": (215, 70, 60)}
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
NO_ANALYTICS = {"CI": "1"}


def _rr():
    import rerun as rr  # imported lazily: `scc-net run` without a viewer never loads it

    return rr


# ---------------------------------------------------------------- what a run needs for its entities


@dataclass(frozen=True)
class RunInfo:
    """The facts about a run that its entities depend on."""

    run_id: str
    S: int
    dt: float
    scheme: str
    n_z: tuple[int, ...]
    n_y: tuple[int, ...]

    @classmethod
    def from_spec(cls, spec: Any, scenario: Any = None) -> "RunInfo":
        """From a run spec (dict as in a recording, or `RunSpec`) and optionally its parsed `Scenario`.

        Without `scenario`, the spec's scenario document (validated when the run started) is read
        directly, which keeps `scc-net view` from importing torch and python-control.
        """
        d = spec if isinstance(spec, dict) else vars(spec)
        if scenario is not None:
            n_z = tuple(s.n_z for s in scenario.sensors)
            n_y = tuple(s.n_y for s in scenario.sensors)
            dt = float(scenario.dt)
        else:
            doc = d["scenario"]
            sensors = doc["sensors"]
            n_z = tuple(int(s["n_z"]) for s in sensors)
            n_y = tuple(len(s["C"]) if "C" in s else int(s["n_y"]) for s in sensors)
            dt = float(doc.get("dt", 0.1))
        return cls(run_id=str(d["run_id"]), S=len(n_z), dt=dt, scheme=str(d["scheme"]), n_z=n_z, n_y=n_y)

    def granted_bits(self, r: np.ndarray) -> np.ndarray:
        """(T, S) bits granted per slot from grants r (T, S): r n_z; uc sends 64 n_y, none nothing."""
        r = np.asarray(r, dtype=np.float64).reshape(-1, self.S)
        if self.scheme in ("uc", "no-control"):
            return np.broadcast_to(64.0 * np.array(self.n_y, dtype=np.float64), r.shape).copy()
        if self.scheme == "none":
            return np.zeros_like(r)
        return r * np.array(self.n_z, dtype=np.float64)


def blueprint(S: int):
    """The layout: the plane (left), bits, queue, cost, estimation error and noise states (right)."""
    import rerun.blueprint as rrb

    trail = rrb.VisibleTimeRanges(timeline="slot", start=rrb.TimeRangeBoundary.infinite(),
                                  end=rrb.TimeRangeBoundary.cursor_relative(seq=0))
    plane = rrb.Spatial2DView(
        name="plane: true, estimated, desired (ctl blue/orange/purple, unctl green/red/brown)",
        origin="/", contents=["+ /plane/**"],
        overrides={f"/plane/{v}/{k}": trail for v in VEHICLES for k in KINDS},
        background=(250, 250, 250))
    series = [
        rrb.TimeSeriesView(name=f"bits per slot, last {BITS_WINDOW} slots: granted (lines), admitted (dots)",
                           origin="/bits", plot_legend=rrb.PlotLegend(visible=False),
                           time_ranges=rrb.VisibleTimeRange("slot", start=rrb.TimeRangeBoundary.cursor_relative(
                               seq=-BITS_WINDOW), end=rrb.TimeRangeBoundary.cursor_relative(seq=0))),
        rrb.TimeSeriesView(name="virtual queue V", origin="/queue", plot_legend=rrb.PlotLegend(visible=False)),
        rrb.TimeSeriesView(name="LQR cost J_t", origin="/cost", plot_legend=rrb.PlotLegend(visible=False)),
        rrb.TimeSeriesView(name="estimation error |x - x_hat|^2 / 8", origin="/error",
                           plot_legend=rrb.PlotLegend(visible=False)),
        rrb.StateTimelineView(name="noise state per sensor", origin="/noise"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(plane, rrb.Vertical(*series, row_shares=[3, 2, 3, 3, 0.8 + 1.1 * S]), column_shares=[5, 4]),
        rrb.TimePanel(timeline="slot", state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        auto_views=False,
    )


def _log_static(rec, run: RunInfo) -> None:
    """Styles and the y-up flip of the plane (2-D views draw y down)."""
    rr = _rr()
    rec.log("plane", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    for v in VEHICLES:
        for k in KINDS:
            rec.log(f"plane/{v}/{k}", rr.LineStrips2D.from_fields(
                colors=[COLORS[v, k]], radii=[rr.components.Radius.ui_points(WIDTH[k])]), static=True)
        rec.log(f"plane/{v}/now", rr.Points2D.from_fields(
            colors=[COLORS[v, k] for k in KINDS], radii=[rr.components.Radius.ui_points(5.0)] * len(KINDS)), static=True)
    for s in range(run.S):
        c = SENSOR_COLORS[s % len(SENSOR_COLORS)]
        rec.log(f"bits/granted/{s}", rr.SeriesLines(colors=c, widths=1.5, names=f"granted s{s}"), static=True)
        rec.log(f"bits/admitted/{s}", rr.SeriesPoints(colors=c, marker_sizes=1.5, names=f"admitted s{s}"),
                static=True)
        rec.log(f"noise/{s}", rr.StateConfiguration(values=["good", "bad"], labels=["good", "bad"],
                                                      colors=[NOISE_COLORS["good"], NOISE_COLORS["bad"]]),
                static=True)
    rec.log("queue/V", rr.SeriesLines(colors=(70, 70, 70), widths=1.5, names="V"), static=True)
    rec.log("cost/lqr", rr.SeriesLines(colors=(31, 119, 180), widths=1.5, names="J_t"), static=True)
    rec.log("error/est", rr.SeriesLines(colors=(255, 127, 14), widths=1.5, names="est"), static=True)


def _log(rec, run: RunInfo, slots: np.ndarray, *, x=None, x_hat=None, x_des=None, cost=None, bits_granted=None,
         bits_admitted=None, V=None, bad=None, prev: dict | None = None) -> dict:
    """Log T slots column-wise; every piece is optional, arrays have T rows.

    prev maps (vehicle, kind) to the position at slot slots[0] - 1 (where the first segment starts);
    returns the same map at the last slot, for the next call.
    """
    rr = _rr()
    slots = np.asarray(slots, dtype=np.int64)
    T = len(slots)
    if T == 0:
        return dict(prev or {})
    idx = [rr.TimeColumn("slot", sequence=slots), rr.TimeColumn("time", duration=slots * run.dt)]
    send = lambda path, cols: rec.send_columns(path, indexes=idx, columns=cols)
    prev = dict(prev or {})
    states = {"true": x, "estimate": x_hat, "desired": x_des}
    for v in VEHICLES:
        heads = []
        for k in KINDS:
            if states[k] is None:
                continue
            p = np.asarray(states[k], dtype=np.float64).reshape(T, -1)[:, _POS[v]]
            start = prev.get((v, k), p[0])
            starts = np.vstack([np.asarray(start).reshape(1, 2), p[:-1]])
            send(f"plane/{v}/{k}", rr.LineStrips2D.columns(strips=np.stack([starts, p], axis=1)))
            prev[v, k] = p[-1]
            heads.append(p)
        if len(heads) == len(KINDS):  # colours are static, one per kind
            send(f"plane/{v}/now", rr.Points2D.columns(
                positions=np.stack(heads, axis=1).reshape(T * len(KINDS), 2)).partition([len(KINDS)] * T))
    if cost is not None:
        send("cost/lqr", rr.Scalars.columns(scalars=np.asarray(cost, dtype=np.float64).reshape(T)))
    if x is not None and x_hat is not None:
        e = np.asarray(x, dtype=np.float64).reshape(T, 8) - np.asarray(x_hat, dtype=np.float64).reshape(T, 8)
        send("error/est", rr.Scalars.columns(scalars=(e**2).sum(axis=1) / 8))
    if V is not None:
        send("queue/V", rr.Scalars.columns(scalars=np.asarray(V, dtype=np.float64).reshape(T)))
    for name, arr in (("granted", bits_granted), ("admitted", bits_admitted)):
        if arr is not None:
            arr = np.asarray(arr, dtype=np.float64).reshape(T, run.S)
            for s in range(run.S):
                send(f"bits/{name}/{s}", rr.Scalars.columns(scalars=arr[:, s]))
    if bad is not None:
        bad = np.asarray(bad, dtype=bool).reshape(T, run.S)
        for s in range(run.S):
            send(f"noise/{s}", [*rr.Scalars.columns(scalars=bad[:, s].astype(np.float64)),
                                *rr.StateChange.columns(state=np.where(bad[:, s], "bad", "good").tolist())])
    return prev


def _properties(rec, spec: dict) -> None:
    """The run's spec as a recording property (shown when the recording is selected)."""
    rr = _rr()
    keep = {k: v for k, v in spec.items() if isinstance(v, (str, int, float)) and not isinstance(v, bool)}
    keep.update({k: str(spec[k]) for k in ("policy", "rate", "budget") if k in spec})  # may be None
    keep["scenario"] = str(spec.get("scenario", {}).get("name", ""))
    rec.send_property("run", rr.AnyValues(**keep))


# ---------------------------------------------------------------- offline: MCAP -> .rrd


def to_rerun(recording, rrd_path: Path | str) -> Path:
    """Write a Rerun .rrd of a recording (a `recording.Recording` or the path of its MCAP file).

    Converts the complete slots (all of them for an intact file; up to where reading stopped for a
    truncated one, see `Recording.truncated`). Returns the .rrd path.
    """
    from . import recording as recmod

    rec_ = recording if isinstance(recording, recmod.Recording) else recmod.read(recording)
    rr = _rr()
    run = RunInfo.from_spec(rec_.spec)
    rrd_path = Path(rrd_path)
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id=APP_ID, recording_id=run.run_id)
    rec.save(rrd_path, default_blueprint=blueprint(run.S))
    rec.send_recording_name(run.run_id)
    _properties(rec, rec_.spec)
    _log_static(rec, run)
    if rec_.complete_slots > 0:
        s = rec_.series()
        _log(rec, run, np.arange(rec_.complete_slots), x=s["x"], x_hat=s["x_hat"], x_des=s["x_des"], cost=s["cost"],
             bits_granted=run.granted_bits(s["r"]), bits_admitted=s["bits_admitted"], V=s["V"], bad=s["bad"])
    rec.flush()
    rec.disconnect()  # closes the file sink (writes the footer)
    return rrd_path


# ---------------------------------------------------------------- the Rerun executable


def rerun_executable() -> str:
    """The native `rerun` binary shipped in the rerun-sdk wheel (not the Python wrapper script)."""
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


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers bind: TIME-WAIT is free
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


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


def web_url(web_port: int, grpc_port: int) -> str:
    return (f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy")


def grpc_url(grpc_port: int) -> str:
    return f"rerun+http://127.0.0.1:{grpc_port}/proxy"


def serve_web(rrd: Path | None, web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT,
              log=None) -> subprocess.Popen:
    """Start `rerun` serving the web viewer and a gRPC server on 127.0.0.1 (with `rrd` loaded, or empty
    for an SDK to stream into). Returns once both ports listen; the caller stops the process."""
    for p in (web_port, grpc_port):
        if not _port_free(p):
            raise RuntimeError(f"port {p} on 127.0.0.1 is in use (choose another with --port/--grpc-port)")
    cmd = [rerun_executable(), "--web-viewer", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
           "--bind", "127.0.0.1"]
    if rrd is not None:
        cmd.append(str(rrd))
    proc = subprocess.Popen(cmd, env=_env(), stdin=subprocess.DEVNULL, stdout=log or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT if log else subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_port(grpc_port, proc, 30.0)
        _wait_port(web_port, proc, 30.0)
    except BaseException:
        stop(proc)
        raise
    return proc


def spawn_native(rrd: Path | None = None, grpc_port: int = DEFAULT_GRPC_PORT) -> subprocess.Popen:
    """Start the native viewer, detached (it outlives us): on `rrd`, or listening on `grpc_port`."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError("no display for the native Rerun viewer (DISPLAY/WAYLAND_DISPLAY unset); "
                           "use --web to serve the web viewer instead")
    cmd = [rerun_executable()]
    if rrd is not None:
        cmd.append(str(rrd))
    else:
        if not _port_free(grpc_port):  # a viewer is already listening there: stream into it
            return None
        cmd += ["--port", str(grpc_port), "--expect-data-soon"]
    proc = subprocess.Popen(cmd, env=_env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    if rrd is None:
        _wait_port(grpc_port, proc, 30.0)
    return proc


def stop(proc: subprocess.Popen | None, grace: float = 5.0) -> None:
    """End a viewer process we started (its whole session: the binary has helper children)."""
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


# ---------------------------------------------------------------- live


class LiveView:
    """Streams a running emulation to Rerun, slot by slot, with the entities and layout of `to_rerun`.

    mode "spawn": a native viewer (started on 127.0.0.1:grpc_port unless one listens there already);
    mode "web": `rerun` serving the web viewer on 127.0.0.1:web_port (see `url`), stopped by `close`;
    mode "save": no viewer, only the .rrd at `save` (also allowed alongside the other modes).
    Slots are buffered and sent every `flush_s` seconds as one batch (about 5 ms of Python per send
    on this machine, whatever the number of slots in it); `close` sends the rest.
    """

    def __init__(self, spec: Any, scenario: Any = None, mode: str = "spawn", *, web_port: int = DEFAULT_WEB_PORT,
                 grpc_port: int = DEFAULT_GRPC_PORT, save: Path | str | None = None, flush_s: float = 0.2):
        if mode not in ("spawn", "web", "save"):
            raise ValueError(f"LiveView mode: expected spawn, web or save, got {mode!r}")
        if mode == "save" and save is None:
            raise ValueError("LiveView mode save: needs save=PATH")
        rr = _rr()
        self.run = RunInfo.from_spec(spec, scenario)
        self.mode = mode
        self.proc: subprocess.Popen | None = None
        self.url: str | None = None
        self._prev: dict = {}
        self._last = -2  # slot of the last plane segment
        self._pending: dict[int, dict] = {}  # on_message: pieces by slot until truth and estimate are in
        self._done: set[int] = set()
        self._buf: list[tuple[int, dict]] = []  # log_slot: slots not sent yet
        self._closed = False
        self.flush_s = flush_s
        self._flushed = time.monotonic()
        bp = blueprint(self.run.S)
        if mode == "spawn":
            self.proc = spawn_native(None, grpc_port)
            self.url = grpc_url(grpc_port)
        elif mode == "web":
            self.proc = serve_web(None, web_port, grpc_port)
            self.url = web_url(web_port, grpc_port)
        self.rec = rr.RecordingStream(application_id=APP_ID, recording_id=self.run.run_id)
        sinks = []
        if mode != "save":
            sinks.append(rr.GrpcSink(grpc_url(grpc_port)))
        if save is not None:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(save)))
        self.rec.set_sinks(*sinks, default_blueprint=bp)
        self.rec.send_recording_name(self.run.run_id)
        d = spec if isinstance(spec, dict) else vars(spec)
        _properties(self.rec, d)
        _log_static(self.rec, self.run)

    def log_slot(self, t: int, truth: np.ndarray | None, estimate: np.ndarray | None = None, grant: np.ndarray | None = None,
                 rx_bits: np.ndarray | None = None, V: float | None = None, bad: np.ndarray | None = None) -> None:
        """Log slot t. truth: the plant's TRUTH vector (x[0:8], x_des[8:16], u, cost[18], ...) or just
        x (8,) with x_des/cost missing; estimate: fusion's ESTIMATE vector (x_hat first 8); grant: r per
        sensor (S,); rx_bits: bits the link admitted per sensor for origin slot t (S,); V: the
        virtual queue; bad: noise state per sensor (S,). Anything None is left out."""
        truth = None if truth is None else np.asarray(truth, dtype=np.float64).ravel()
        pieces: dict[str, Any] = {}
        if truth is not None:
            pieces["x"] = truth[:8][None]
            if truth.size >= 16:
                pieces["x_des"] = truth[8:16][None]
            if truth.size >= 19:
                pieces["cost"] = truth[18:19]
        if estimate is not None:
            pieces["x_hat"] = np.asarray(estimate, dtype=np.float64).ravel()[:8][None]
        if grant is not None:
            pieces["bits_granted"] = self.run.granted_bits(np.asarray(grant).reshape(1, -1))
        if rx_bits is not None:
            pieces["bits_admitted"] = np.asarray(rx_bits, dtype=np.float64).reshape(1, -1)
        if V is not None:
            pieces["V"] = np.array([float(V)])
        if bad is not None:
            pieces["bad"] = np.asarray(bad, dtype=bool).reshape(1, -1)
        self._buf.append((int(t), pieces))
        if time.monotonic() - self._flushed >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Send what `log_slot` buffered: runs of consecutive slots with the same pieces go as one batch."""
        buf, self._buf = self._buf, []
        self._flushed = time.monotonic()
        i = 0
        while i < len(buf):
            t0, first = buf[i]
            keys = set(first)
            j = i + 1
            while j < len(buf) and set(buf[j][1]) == keys and buf[j][0] == buf[j - 1][0] + 1:
                j += 1
            run = buf[i:j]
            slots = np.array([t for t, _ in run])
            pieces = {k: np.concatenate([p[k] for _, p in run]) for k in keys}
            moves = "x" in keys or "x_hat" in keys
            prev = self._prev if t0 == self._last + 1 else {}  # a gap starts new segments
            prev = _log(self.rec, self.run, slots, prev=prev, **pieces)
            if moves:
                self._prev, self._last = prev, int(slots[-1])
            i = j

    def on_message(self, topic: str, data: bytes) -> None:
        """Feed every message the launcher hears (topic relative to scc/<run-id>/, or the full key):
        slots are logged once their truth and estimate are in; late pieces at their own slot."""
        from . import wire

        if topic.startswith("scc/"):
            topic = topic.split("/", 2)[2]
        S = self.run.S
        try:
            if topic == "plant/truth":
                t, v = wire.decode_floats(data, wire.T.TRUTH)
                self._piece(t, "truth", v)
            elif topic == "fusion/estimate":
                t, v = wire.decode_floats(data, wire.T.ESTIMATE)
                self._piece(t, "estimate", v)
            elif topic == "rate/grant":
                t, r = wire.decode_grant(data, S)
                self._piece(t, "grant", r)
            elif topic == "rate/queue":
                t, v = wire.decode_floats(data, wire.T.QUEUE, 1)
                self._piece(t, "V", float(v[0]))
            elif topic == "plant/noise":
                t, bad = wire.decode_flags(data, wire.T.NOISE)
                self._piece(t, "bad", bad)
            elif topic.startswith("link/rx/"):
                cw, status, _ = wire.decode_rx(data)
                if cw.slot != wire.NO_SLOT and status.name in ("ADMITTED", "TRUNCATED", "LOST", "IN_FLIGHT"):
                    self._rx(cw.slot, cw.sensor, cw.bits)
        except (wire.WireError, ValueError, IndexError):
            pass  # malformed traffic is the link's business

    def _piece(self, t: int, name: str, value) -> None:
        if t in self._done:
            if name in ("grant", "V", "bad"):
                self.log_slot(t, None, **{name: value})
            return
        p = self._pending.setdefault(t, {})
        p[name] = value
        if "truth" in p and "estimate" in p:
            self._emit(t)

    def _rx(self, t: int, s: int, bits: int) -> None:
        if t in self._done:
            self._log_rx_one(t, s, bits)
            return
        p = self._pending.setdefault(t, {})
        p.setdefault("rx", {})[s] = bits

    def _log_rx_one(self, t: int, s: int, bits: int) -> None:
        self.flush()  # keep the slot order of what was buffered
        rr = _rr()
        self.rec.send_columns(f"bits/admitted/{s}", indexes=[rr.TimeColumn("slot", sequence=[t]),
                                                             rr.TimeColumn("time", duration=[t * self.run.dt])],
                              columns=rr.Scalars.columns(scalars=[float(bits)]))

    def _emit(self, t: int) -> None:
        p = self._pending.pop(t)
        rx = p.get("rx", {})
        full = len(rx) == self.run.S
        self.log_slot(t, p["truth"], p["estimate"], p.get("grant"),
                      np.array([rx[s] for s in range(self.run.S)], dtype=np.float64) if full else None,
                      p.get("V"), p.get("bad"))
        if not full:
            for s, b in rx.items():
                self._log_rx_one(t, s, b)
        self._done.add(t)

    def close(self, keep_serving: bool = False) -> None:
        """Flush; stop a web server we started unless keep_serving (then `wait` or stop it later)."""
        if self._closed:
            return
        self._closed = True
        for t in sorted(self._pending):
            p = self._pending.pop(t)
            if "truth" in p or "estimate" in p:
                self.log_slot(t, p.get("truth"), p.get("estimate"), p.get("grant"), None, p.get("V"), p.get("bad"))
            for s, b in p.get("rx", {}).items():
                self._log_rx_one(t, s, b)
        self.flush()
        self.rec.flush()
        self.rec.disconnect()  # before the server goes, or the gRPC sink complains
        if self.mode == "web" and not keep_serving:
            stop(self.proc)
            self.proc = None

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait(self) -> None:
        """Web mode: serve until Ctrl-C, then stop the server."""
        try:
            while self.proc is not None and self.proc.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            stop(self.proc)
            self.proc = None


# ---------------------------------------------------------------- `scc-net view`


def add_view_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("view", help="show a recording in the Rerun viewer", description=(
        "Convert a recording (run.mcap, as `scc-net run` writes it) to a Rerun .rrd and open it: in the native "
        "viewer, or with --web in the Rerun web viewer served on 127.0.0.1 (no internet needed) until Ctrl-C. "
        "A truncated recording converts up to its last complete slot. An .rrd file is opened as it is."))
    p.add_argument("file", type=Path, metavar="FILE", help="run.mcap (or an .rrd to open as is)")
    p.add_argument("--rrd", type=Path, default=None, metavar="OUT",
                   help="where to write the .rrd (default: next to FILE, FILE with suffix .rrd)")
    p.add_argument("--no-open", action="store_true", help="only write the .rrd")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of the native one")
    p.add_argument("--port", type=int, default=DEFAULT_WEB_PORT, metavar="P",
                   help="web viewer port (default: %(default)s)")
    p.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT, metavar="Q",
                   help="gRPC port the web viewer reads the data from (default: %(default)s)")
    return p


def convert(path: Path, out: Path | None = None, err=None) -> Path:
    """FILE -> .rrd with messages for the user (on `err`, default stderr); raises ValueError with a clear reason."""
    err = err or sys.stderr
    from . import recording as recmod

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    if path.suffix == ".rrd" and out is None:
        return path
    try:
        rec = recmod.read(path)
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - anything else unreadable is a bad file, said plainly
        raise ValueError(f"{path}: not a readable MCAP recording ({type(e).__name__}: {e})") from None
    if rec.truncated:
        print(f"scc-net view: warning: {path} is truncated ({rec.truncated}); converting the {rec.complete_slots} "
              f"complete slots of {rec.spec.get('slots', '?')}", file=err)
    if rec.complete_slots == 0:
        print(f"scc-net view: warning: {path} has no complete slot; the view will be empty", file=err)
    out = Path(out) if out is not None else path.with_suffix(".rrd")
    to_rerun(rec, out)
    print(f"scc-net view: wrote {out} ({rec.complete_slots} slots)", file=err)
    return out


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def cmd_view(args: argparse.Namespace) -> int:
    try:
        rrd = convert(args.file, args.rrd)
        if args.no_open:
            return 0
        if args.web:
            proc = serve_web(rrd, args.port, args.grpc_port)
            print(web_url(args.port, args.grpc_port), flush=True)
            print("scc-net view: serving the Rerun web viewer on 127.0.0.1; Ctrl-C to stop", file=sys.stderr)
            prev = signal.signal(signal.SIGTERM, _interrupt)  # a kill ends the server too
            try:
                proc.wait()
            except KeyboardInterrupt:
                pass
            finally:
                stop(proc)
                signal.signal(signal.SIGTERM, prev)
            return 0
        spawn_native(rrd)
        print(f"scc-net view: opened {rrd} in the Rerun viewer", file=sys.stderr)
        return 0
    except (ValueError, RuntimeError, TimeoutError, OSError) as e:
        print(f"scc-net view: error: {e}", file=sys.stderr)
        return 2


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m scc_net.viewer FILE ...`, the same as `scc-net view FILE ...`."""
    ap = argparse.ArgumentParser(prog="scc-net")
    add_view_parser(ap.add_subparsers(dest="cmd", required=True))
    return cmd_view(ap.parse_args(["view", *(sys.argv[1:] if argv is None else argv)]))


if __name__ == "__main__":
    sys.exit(main())
