"""The live view: a running emulation streamed to Rerun slot by slot, as `scc-net run --rerun` shows it."""
from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scc_net.record.rerun_convert import (APP_ID, PIECES, RunInfo, blueprint, log, log_properties, log_static,
                                          plane_bounds, positions)
from scc_net.record.rerun_server import NATIVE_GRPC_PORT, WebServer, grpc_url, spawn_native

if TYPE_CHECKING:
    from scc_net.emulator.messages import Truth


class LiveView:
    """Streams a running emulation to Rerun, slot by slot, with the entities and layout of `to_rerun`.

    mode "spawn": a native viewer (started on 127.0.0.1:grpc_port unless one listens there already);
    mode "web": a `rerun_server.WebServer` on 127.0.0.1 (ports 0: free ones; the page is `url`),
    stopped by `close`;
    mode "save": no viewer, only the .rrd at `save` (also allowed alongside the other modes).
    Slots are buffered and sent every `flush_s` seconds as one batch (about 5 ms of Python per send
    on this machine, whatever the number of slots in it); `close` sends the rest.
    """

    def __init__(self, spec: Any, scenario: Any = None, mode: str = "spawn", *, web_port: int = 0,
                 grpc_port: int | None = None, save: Path | str | None = None, flush_s: float = 0.2):
        if mode not in ("spawn", "web", "save"):
            raise ValueError(f"LiveView mode: expected spawn, web or save, got {mode!r}")
        if mode == "save" and save is None:
            raise ValueError("LiveView mode save: needs save=PATH")
        import rerun as rr

        self.run = RunInfo.from_spec(spec, scenario)
        from scc_net.core.scenario import parse
        from scc_net.emulator.messages import Sizes

        d = spec if isinstance(spec, dict) else vars(spec)
        self.sizes = Sizes.of(scenario if scenario is not None else parse(d["scenario"]))
        self.mode = mode
        self.server: WebServer | None = None
        self.url: str | None = None
        self._prev: dict = {}
        self._last = -2  # slot of the last plane segment
        self._pending: dict[int, dict] = {}  # on_message: pieces by slot until truth and estimate are in
        self._done: set[int] = set()
        self._buf: list[tuple[int, dict]] = []  # log_slot: slots not sent yet
        self._closed = False
        self._extent: list[np.ndarray] = []  # per flush: min and max of the positions sent
        self.flush_s = flush_s
        self._flushed = time.monotonic()
        sink_url = None
        if mode == "spawn":
            port = NATIVE_GRPC_PORT if grpc_port is None else grpc_port
            spawn_native(None, port)
            self.url = sink_url = grpc_url(port)
        elif mode == "web":
            self.server = WebServer(web_port, grpc_port or 0)
            self.url, sink_url = self.server.url, self.server.grpc_url
        self.rec = rr.RecordingStream(application_id=APP_ID, recording_id=self.run.run_id)
        sinks = []
        if sink_url is not None:
            sinks.append(rr.GrpcSink(sink_url))
        if save is not None:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(save)))
        try:
            self.rec.set_sinks(*sinks, default_blueprint=self._blueprint())
        except BaseException:
            self.stop()
            raise
        self.rec.send_recording_name(self.run.run_id)
        log_properties(self.rec, spec if isinstance(spec, dict) else vars(spec))
        log_static(self.rec, self.run)

    def log_slot(self, t: int, truth: "Truth | None", x_hat: np.ndarray | None = None, grant: np.ndarray | None = None,
                 rx_bits: np.ndarray | None = None, V: float | None = None, bad: np.ndarray | None = None) -> None:
        """Log slot t. truth: the plant's `messages.Truth`; x_hat: the fusion's estimate (n_x,); grant: r per
        sensor (S,); rx_bits: bits the link admitted per sensor for origin slot t (S,); V: the
        virtual queue; bad: noise state per sensor (S,). Anything None is left out."""
        pieces: dict[str, Any] = {}
        if truth is not None:
            pieces["x"], pieces["x_des"] = truth.x[None], truth.x_des[None]
            pieces["cost"] = np.array([truth.cost])
        if x_hat is not None:
            pieces["x_hat"] = np.asarray(x_hat, dtype=np.float64)[None]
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
            pos = np.concatenate([np.empty((0, 2))] + [positions(pieces[key], self.run.parts, k) for key, k in PIECES
                                                         if key in pieces])
            if len(pos):
                self._extent += [pos.min(axis=0), pos.max(axis=0)]
            moves = "x" in keys or "x_hat" in keys
            prev = self._prev if t0 == self._last + 1 else {}  # a gap starts new segments
            prev = log(self.rec, self.run, slots, prev=prev, **pieces)
            if moves:
                self._prev, self._last = prev, int(slots[-1])
            i = j

    def on_message(self, topic: str, data: bytes) -> None:
        """Feed every message the launcher hears (topic relative to scc/<run-id>/, or the full key):
        slots are logged once their truth and estimate are in; late pieces at their own slot."""
        from scc_net.emulator import dataflow, messages, wire

        if topic.startswith("scc/"):
            topic = topic.split("/", 2)[2]
        kind = dataflow.message_type(topic)
        if kind not in (messages.Truth, messages.Estimate, messages.Grant, messages.Queue, messages.Noise, messages.Rx):
            return
        try:
            msg = kind.decode(data, self.sizes)
        except (wire.WireError, ValueError, IndexError):
            return  # malformed traffic is the link's business
        if isinstance(msg, messages.Truth):
            self._piece(msg.slot, "truth", msg)
        elif isinstance(msg, messages.Estimate):
            self._piece(msg.slot, "estimate", msg.x_hat)
        elif isinstance(msg, messages.Grant):
            self._piece(msg.slot, "grant", msg.r)
        elif isinstance(msg, messages.Queue):
            self._piece(msg.slot, "V", msg.V)
        elif isinstance(msg, messages.Noise):
            self._piece(msg.slot, "bad", msg.bad)
        else:
            cw = msg.codeword
            if cw.slot != wire.NO_SLOT and msg.status.name in ("ADMITTED", "TRUNCATED", "LOST", "IN_FLIGHT"):
                self._rx(cw.slot, cw.sensor, cw.bits)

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
        import rerun as rr

        self.flush()  # keep the slot order of what was buffered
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
        """Flush (once); stop a web server we started unless keep_serving (then `wait` or close again)."""
        if not self._closed:
            self._closed = True
            for t in sorted(self._pending):
                p = self._pending.pop(t)
                if "truth" in p or "estimate" in p:
                    self.log_slot(t, p.get("truth"), p.get("estimate"), p.get("grant"), None, p.get("V"), p.get("bad"))
                for s, b in p.get("rx", {}).items():
                    self._log_rx_one(t, s, b)
            self.flush()
            if self._extent:  # the run is over: frame every path whole, as the file's view does
                self.rec.send_blueprint(self._blueprint(plane_bounds(np.array(self._extent))))
            self.rec.flush()
            self.rec.disconnect()  # before the server goes, or the gRPC sink complains
        if not keep_serving:
            self.stop()

    def _blueprint(self, bounds=None):
        return blueprint(self.run.S, self.run.planar, self.run.series, bounds)

    def stop(self) -> None:
        """Stop a web server we started (if any)."""
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait(self) -> None:
        """Web mode: serve until Ctrl-C (or SIGTERM/SIGHUP under `core.interrupt.signals_interrupt`), then stop."""
        if self.server is not None:
            self.server.wait()
            self.server = None
