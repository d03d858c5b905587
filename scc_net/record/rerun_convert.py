"""MCAP recording -> Rerun: the entities, their styles and the layout, shared by the file and the live view.

One set of entities and one blueprint serve both the offline conversion (`to_rerun`, bulk
`send_columns`) and the live stream (`rerun_live.LiveView`, one row per slot); both go through `log`.

Entities (timelines `slot`, a sequence, and `time`, slot x dt as a duration), per object of the scene
(`core.layout`; the paper's scenes: `vehicle`, controlled, and `autonomous`):

    plane/<object>/{true,estimate,desired}      an object with a planar position (double integrator,
                                                integrator): LineStrips2D, one segment per slot
                                                (p_{t-1} -> p_t); the plane view shows them from slot 0
                                                to the cursor. A passive object (policy "none") has no
                                                reference, so no desired path.
    plane/<object>/now                          Points2D: true, estimate (, desired) at the cursor
    states/<object>/<state>/{true,estimate}     any other object (a cart-pole): Scalars per state,
                                                one time-series view per object
    bits/granted/<s>, bits/admitted/<s>         Scalars: bits granted (r x n_z; 64 n_y for uc) and
                                                let onto the link, per slot and sensor
    queue/V                                     Scalars: the rate agent's virtual queue
    cost/lqr                                    Scalars: J_t = e'Qe + u'Ru of the controlled objects
    error/est                                   Scalars: ||x - x_hat||^2 / n_x
    noise/<s>                                   Scalars 0 good / 1 bad, and StateChange "good"/"bad"

Colours are `scc-net plot`'s: controlled objects and the cost tab:blue, autonomous ones and the
estimation error tab:red, passive ones tab:green, the queue tab:purple, bad noise its shading; the
estimate is the object's colour lightened, the desired path darkened.
"""
from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence, TextIO

import numpy as np

from scc_net.core import layout

APP_ID = "scc-net"
KINDS = ("true", "estimate", "desired")
SERIES_KINDS = ("true", "estimate")  # a non-planar object's states
PIECES = (("x", "true"), ("x_hat", "estimate"), ("x_des", "desired"))  # a recording's series -> kinds

Rgb = tuple[int, int, int]
CTL: Rgb = (31, 119, 180)  # matplotlib tab:blue, as plots.CTL
UNCTL: Rgb = (214, 39, 40)  # tab:red, as plots.UNCTL
PASSIVE: Rgb = (44, 160, 44)  # tab:green, as plots.PASSIVE
QUEUE: Rgb = (148, 103, 189)  # tab:purple, plots' queue line
BAD: Rgb = (251, 211, 189)  # plots.BAD, the shading of bad-noise slots
GOOD: Rgb = (222, 228, 236)
ROLE_COLORS: dict[str, Rgb] = {"controlled": CTL, "autonomous": UNCTL, "passive": PASSIVE}
ROLE_WORDS = {"controlled": "controlled blue", "autonomous": "autonomous red", "passive": "passive green"}


def _mix(c: Rgb, to: Rgb, f: float) -> Rgb:
    return tuple(round(a + (b - a) * f) for a, b in zip(c, to))  # type: ignore[return-value]


def _light(c: Rgb) -> Rgb:
    return _mix(c, (255, 255, 255), 0.5)


COLORS: dict[tuple[str, str], Rgb] = {}  # (role, kind) -> RGB
for _r, _c in ROLE_COLORS.items():
    COLORS[_r, "true"], COLORS[_r, "estimate"], COLORS[_r, "desired"] = _c, _light(_c), _mix(_c, (0, 0, 0), 0.5)
WIDTH = {"true": 2.0, "estimate": 1.5, "desired": 1.5}  # UI points
BITS_WINDOW = 60  # slots shown in the bits plot (time-sharing alternates r slot by slot)
SENSOR_COLORS: list[Rgb] = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
STATE_COLORS = SENSOR_COLORS  # a non-planar object's states, one colour each, the estimate lightened
BOUNDS_MARGIN = 0.06  # of the paths' extent, on each side of the plane view


def _rr():
    import rerun as rr  # imported lazily: `scc-net run` without a viewer never loads it

    return rr


def esc(name: str) -> str:
    """An object's or a state's name as one entity path part (a scenario's names may hold spaces, dots)."""
    return _rr().escape_entity_path_part(name)


def kinds(role: str) -> tuple[str, ...]:
    """What the plane shows of a planar object in `role`: a passive one follows no reference."""
    return KINDS[:2] if role == "passive" else KINDS


@dataclass(frozen=True)
class RunInfo:
    """The facts about a run that its entities depend on."""

    run_id: str
    S: int
    dt: float
    scheme: str
    n_z: tuple[int, ...]
    n_y: tuple[int, ...]
    parts: tuple[layout.Part, ...] = ()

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
            doc = scenario.source
        else:
            doc = d["scenario"]
            sensors = doc["sensors"]
            n_z = tuple(int(s["n_z"]) for s in sensors)
            n_y = tuple(len(s["C"]) if "C" in s else int(s["n_y"]) for s in sensors)
            dt = float(doc.get("dt", 0.1))
        return cls(run_id=str(d["run_id"]), S=len(n_z), dt=dt, scheme=str(d["scheme"]), n_z=n_z, n_y=n_y,
                   parts=tuple(layout.parts(doc)))

    @property
    def n_x(self) -> int:
        return sum(p.n for p in self.parts)

    @property
    def planar(self) -> tuple[tuple[str, str], ...]:
        """(name, role) of the objects drawn in the plane, in scene order."""
        return tuple((p.name, p.role) for p in self.parts if p.planar)

    @property
    def series(self) -> tuple[str, ...]:
        """Names of the objects drawn as time series, in scene order."""
        return tuple(p.name for p in self.parts if not p.planar)

    def granted_bits(self, r: np.ndarray) -> np.ndarray:
        """(T, S) bits granted per slot from grants r (T, S): r n_z; uc sends 64 n_y, none nothing."""
        r = np.asarray(r, dtype=np.float64).reshape(-1, self.S)
        if self.scheme in ("uc", "no-control"):
            return np.broadcast_to(64.0 * np.array(self.n_y, dtype=np.float64), r.shape).copy()
        if self.scheme == "none":
            return np.zeros_like(r)
        return r * np.array(self.n_z, dtype=np.float64)


Bounds = tuple[tuple[float, float], tuple[float, float]]
# Three columns: the scene (the plane, and a time-series view per object that has no planar position);
# the channel (bits per sensor, the rate agent's virtual queue, the noise states); the outcome (the LQR
# cost, the estimation error). Side by side, every panel shares the window's height with at most two
# others, so all of them stay readable down to a 1000x650 window (tests/test_viewer_browser.py checks
# it there and at 1920x1080).
COLUMN_SHARES = (4, 3, 3)
PLANE_SHARE = 2  # of the scene column, against 1 for each object's time series
# Right column: cost and error, half each. A time series labels its y axis only at steps of a power
# of ten that lie over about 30 points apart (egui_plot), so a short plot of 0..60 keeps only "0":
# half of a 650-point window's column (over 240 points of plot) labels ranges up to 7.5 x 10^k.
SERIES_SHARES = (1, 1)
# Points of panel height in the smallest window meant to be read (1000x650, less the top bar and the
# collapsed time panel). A state timeline draws each lane at a fixed 40 points, under a 60-point head,
# so the middle column's shares are these points: the noise strips get what their lanes take there.
SMALL_PANEL_HEIGHT = 580
NOISE_HEAD, NOISE_LANE = 60, 40
QUEUE_H = 130  # the queue's plot: labels for a flat 0 (its usual state: -1, 0, 1)
BITS_MIN = 160  # the bits plot's legend (a line per sensor, 4 here) and its axes


def channel_shares(S: int) -> tuple[float, float, float]:
    """Heights of the bits, the queue and the noise strips in the middle column: the strips and the
    queue get the points they need in the smallest window, the bits the rest (at least BITS_MIN)."""
    noise = NOISE_HEAD + NOISE_LANE * S
    return float(max(SMALL_PANEL_HEIGHT - noise - QUEUE_H, BITS_MIN)), float(QUEUE_H), float(noise)


def positions(states: np.ndarray, parts: Sequence[layout.Part], kind: str = "true") -> np.ndarray:
    """(N, 2) plane positions, object after object, of the planar objects that draw `kind` in
    states (T, n_x); (0, 2) for a scene without any."""
    st = np.asarray(states, dtype=np.float64).reshape(-1, sum(p.n for p in parts))
    pos = [st[:, p.start:p.start + 2] for p in parts if p.planar and kind in kinds(p.role)]
    return np.concatenate(pos) if pos else np.empty((0, 2))


def plane_bounds(points: np.ndarray) -> Bounds | None:
    """The plane view's x and y ranges around positions (N, 2), with a margin so no path touches the
    edge; in the view's coordinates, where y is flipped (see `log_static`). None without points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return None
    lo, hi = p.min(axis=0), p.max(axis=0)
    pad = BOUNDS_MARGIN * max(float((hi - lo).max()), 1e-6)
    return (float(lo[0] - pad), float(hi[0] + pad)), (float(-hi[1] - pad), float(-lo[1] + pad))


def plane_name(roles: Sequence[str]) -> str:
    """The plane view's title: the colour of each role in the scene, then the kinds' shades."""
    words = [ROLE_WORDS[r] for r in ROLE_WORDS if r in roles]
    return "; ".join([*([", ".join(words)] if words else []), "estimate light, desired dark"])


def _scene_views(planar: Sequence[tuple[str, str]], series: Sequence[str], bounds: Bounds | None):
    """The left column: the plane (if any object is planar) above a time-series view per other object."""
    import rerun.blueprint as rrb

    views, shares = [], []
    if planar or not series:  # an empty scene still gets its (empty) plane
        trail = rrb.VisibleTimeRanges(timeline="slot", start=rrb.TimeRangeBoundary.infinite(),
                                      end=rrb.TimeRangeBoundary.cursor_relative(seq=0))
        views.append(rrb.Spatial2DView(
            name=plane_name([r for _, r in planar]), origin="/", contents=["+ /plane/**"],
            overrides={f"/plane/{esc(n)}/{k}": trail for n, r in planar for k in kinds(r)},
            visual_bounds=None if bounds is None else rrb.VisualBounds2D(x_range=bounds[0], y_range=bounds[1]),
            background=(250, 250, 250)))
        shares.append(PLANE_SHARE)
    for name in series:
        views.append(rrb.TimeSeriesView(name=f"{name}: states, estimate light", origin=f"/states/{esc(name)}",
                                        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=True)))
        shares.append(1)
    return views[0] if len(views) == 1 else rrb.Vertical(*views, row_shares=shares)


def blueprint(S: int, planar: Sequence[tuple[str, str]] = (), series: Sequence[str] = (),
              bounds: Bounds | None = None):
    """The layout: the scene (left: the plane with the (name, role) objects of `planar`, a time-series
    view per object of `series`); the bits, the queue and the noise states (middle); the cost and the
    estimation error (right), tall enough that their y axes keep their labels (see SERIES_SHARES).

    bounds (see `plane_bounds`) frame every path whole; without them (a live run, until it ends)
    the view fits what has arrived."""
    import rerun.blueprint as rrb

    legend = rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=True)
    hidden = rrb.PlotLegend(visible=False)
    bits = rrb.TimeSeriesView(
        name="bits granted, dots admitted", origin="/bits",
        plot_legend=legend, time_ranges=rrb.VisibleTimeRange(
            "slot", start=rrb.TimeRangeBoundary.cursor_relative(seq=-BITS_WINDOW),
            end=rrb.TimeRangeBoundary.cursor_relative(seq=0)))
    queue = rrb.TimeSeriesView(name="virtual queue V", origin="/queue", plot_legend=hidden)
    series_views = [
        rrb.TimeSeriesView(name="LQR cost J_t", origin="/cost", plot_legend=hidden),
        rrb.TimeSeriesView(name="estimation error |x-x_hat|^2/n_x", origin="/error", plot_legend=hidden),
    ]
    noise = rrb.StateTimelineView(name="noise state per sensor", origin="/noise")
    return rrb.Blueprint(
        rrb.Horizontal(_scene_views(planar, series, bounds),
                       rrb.Vertical(bits, queue, noise, row_shares=list(channel_shares(S))),
                       rrb.Vertical(*series_views, row_shares=list(SERIES_SHARES)), column_shares=list(COLUMN_SHARES)),
        rrb.TimePanel(timeline="slot", state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        auto_views=False,
    )


def bits_width(s: int, S: int) -> float:
    """Sensor s's granted line width: the first sensor's is widest and drawn first, so lines of
    sensors with equal grants show as nested stripes instead of hiding one another."""
    return 1.5 + 1.5 * (S - 1 - s)


def _plane_styles(rec, p: layout.Part) -> None:
    rr = _rr()
    ks = kinds(p.role)
    for k in ks:
        rec.log(f"plane/{esc(p.name)}/{k}", rr.LineStrips2D.from_fields(
            colors=[COLORS[p.role, k]], radii=[rr.components.Radius.ui_points(WIDTH[k])]), static=True)
    rec.log(f"plane/{esc(p.name)}/now", rr.Points2D.from_fields(
        colors=[COLORS[p.role, k] for k in ks], radii=[rr.components.Radius.ui_points(5.0)] * len(ks)), static=True)


def _series_styles(rec, p: layout.Part) -> None:
    rr = _rr()
    for j, s in enumerate(p.state_names):
        c = STATE_COLORS[j % len(STATE_COLORS)]
        path = f"states/{esc(p.name)}/{esc(s)}"
        rec.log(f"{path}/true", rr.SeriesLines(colors=c, widths=2.0, names=s), static=True)
        rec.log(f"{path}/estimate", rr.SeriesLines(colors=_light(c), widths=1.5, names=f"{s} estimate"), static=True)


def log_static(rec, run: RunInfo) -> None:
    """Styles and the y-up flip of the plane (2-D views draw y down)."""
    rr = _rr()
    if run.planar:
        rec.log("plane", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    for p in run.parts:
        (_plane_styles if p.planar else _series_styles)(rec, p)
    for s in range(run.S):
        c = SENSOR_COLORS[s % len(SENSOR_COLORS)]
        w = bits_width(s, run.S)
        rec.log(f"bits/granted/{s}", rr.SeriesLines(colors=c, widths=w, names=f"sensor {s}"), static=True)
        rec.log(f"bits/admitted/{s}", rr.SeriesPoints(colors=c, marker_sizes=w, names=f"sensor {s}"), static=True)
        rec.log(f"noise/{s}", rr.StateConfiguration(values=["good", "bad"], labels=["good", "bad"],
                                                      colors=[GOOD, BAD]), static=True)
    rec.log("queue/V", rr.SeriesLines(colors=QUEUE, widths=1.5, names="V"), static=True)
    rec.log("cost/lqr", rr.SeriesLines(colors=CTL, widths=1.5, names="J_t"), static=True)
    rec.log("error/est", rr.SeriesLines(colors=UNCTL, widths=1.5, names="est"), static=True)


def _log_plane(send, p: layout.Part, states: dict[str, np.ndarray], prev: dict) -> None:
    """One segment per slot of each of p's paths, from where the last call left off (prev, updated)."""
    rr = _rr()
    ks = kinds(p.role)
    heads = []
    for k in ks:
        if k not in states:
            continue
        pos = states[k][:, p.start:p.start + 2]
        start = prev.get((p.name, k), pos[0])
        starts = np.vstack([np.asarray(start).reshape(1, 2), pos[:-1]])
        send(f"plane/{esc(p.name)}/{k}", rr.LineStrips2D.columns(strips=np.stack([starts, pos], axis=1)))
        prev[p.name, k] = pos[-1]
        heads.append(pos)
    if len(heads) == len(ks):  # colours are static, one per kind
        T = len(heads[0])
        send(f"plane/{esc(p.name)}/now", rr.Points2D.columns(
            positions=np.stack(heads, axis=1).reshape(T * len(ks), 2)).partition([len(ks)] * T))


def _log_series(send, p: layout.Part, states: dict[str, np.ndarray]) -> None:
    rr = _rr()
    for k in SERIES_KINDS:
        if k in states:
            for j, s in enumerate(p.state_names):
                send(f"states/{esc(p.name)}/{esc(s)}/{k}", rr.Scalars.columns(scalars=states[k][:, p.start + j]))


def log(rec, run: RunInfo, slots: np.ndarray, *, x=None, x_hat=None, x_des=None, cost=None, bits_granted=None,
        bits_admitted=None, V=None, bad=None, prev: dict | None = None) -> dict:
    """Log T slots column-wise; every piece is optional, arrays have T rows (states n_x columns).

    prev maps (object name, kind) to the position at slot slots[0] - 1 (where the first segment
    starts); returns the same map at the last slot, for the next call.
    """
    rr = _rr()
    slots = np.asarray(slots, dtype=np.int64)
    T = len(slots)
    if T == 0:
        return dict(prev or {})
    idx = [rr.TimeColumn("slot", sequence=slots), rr.TimeColumn("time", duration=slots * run.dt)]

    def send(path: str, cols) -> None:
        rec.send_columns(path, indexes=idx, columns=cols)

    prev = dict(prev or {})
    states = {k: np.asarray(v, dtype=np.float64).reshape(T, run.n_x)
              for k, v in (("true", x), ("estimate", x_hat), ("desired", x_des)) if v is not None}
    for p in run.parts:
        if p.planar:
            _log_plane(send, p, states, prev)
        else:
            _log_series(send, p, states)
    if cost is not None:
        send("cost/lqr", rr.Scalars.columns(scalars=np.asarray(cost, dtype=np.float64).reshape(T)))
    if "true" in states and "estimate" in states:
        e = states["true"] - states["estimate"]
        send("error/est", rr.Scalars.columns(scalars=(e**2).sum(axis=1) / run.n_x))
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


def log_properties(rec, spec: dict) -> None:
    """The run's spec as a recording property (shown when the recording is selected)."""
    rr = _rr()
    keep = {k: v for k, v in spec.items() if isinstance(v, (str, int, float)) and not isinstance(v, bool)}
    keep.update({k: str(spec[k]) for k in ("policy", "rate", "budget") if k in spec})  # may be None
    keep["scenario"] = str(spec.get("scenario", {}).get("name", ""))
    if "scenario" in spec:  # the scene's objects in order, with their roles: `layout_of` reads them back
        parts = layout.parts(spec["scenario"])
        keep["objects"], keep["roles"] = [p.name for p in parts], [p.role for p in parts]
    rec.send_property("run", rr.AnyValues(**keep))


def to_rerun(recording, rrd_path: Path | str) -> Path:
    """Write a Rerun .rrd of a recording (a `recording.Recording` or the path of its MCAP file).

    Converts the complete slots (all of them for an intact file; up to where reading stopped for a
    truncated one, see `Recording.truncated`). Returns the .rrd path.
    """
    from scc_net.record import recording as recmod

    rec_ = recording if isinstance(recording, recmod.Recording) else recmod.read(recording)
    rr = _rr()
    run = RunInfo.from_spec(rec_.spec)
    rrd_path = Path(rrd_path)
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    s = rec_.series() if rec_.complete_slots > 0 else None
    bounds = None if s is None else plane_bounds(np.concatenate(
        [positions(s[key], run.parts, k) for key, k in PIECES]))
    rec = rr.RecordingStream(application_id=APP_ID, recording_id=run.run_id)
    rec.save(rrd_path, default_blueprint=blueprint(run.S, run.planar, run.series, bounds))
    rec.send_recording_name(run.run_id)
    log_properties(rec, rec_.spec)
    log_static(rec, run)
    if s is not None:
        log(rec, run, np.arange(rec_.complete_slots), x=s["x"], x_hat=s["x_hat"], x_des=s["x_des"], cost=s["cost"],
            bits_granted=run.granted_bits(s["r"]), bits_admitted=s["bits_admitted"], V=s["V"], bad=s["bad"])
    rec.flush()
    rec.disconnect()  # closes the file sink (writes the footer)
    return rrd_path


def layout_of(rrd: Path | str):
    """The blueprint for an scc-net .rrd, rebuilt from its entities (sensors, planar and other objects,
    the paths' extent) in the scene's order with the roles of its properties; None for another
    application's file. Serving a file sends it with this layout (the SDK's file import does not
    carry the file's own blueprint)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    stores = reader.recordings()
    if not stores or stores[0].application_id != APP_ID:
        return None
    f = _entities(reader.stream(store=stores[0]).to_chunks())
    scene = f["scene"] or {_unescape(p): "" for p in sorted(f["planar"] | f["series"])}  # no order: by name
    return blueprint(len(f["sensors"]), [(n, r) for n, r in scene.items() if esc(n) in f["planar"]],
                     [n for n in scene if esc(n) in f["series"]],
                     plane_bounds(np.array(f["points"])) if f["points"] else None)


def _entities(chunks) -> dict[str, Any]:
    """What a file's chunks hold: its sensors' noise entities, the (escaped) names of the objects in the
    plane and of those with time series, every point of the plane's paths, and the scene's objects
    and roles in order from the run's properties (empty for a file without them)."""
    f: dict[str, Any] = {"sensors": set(), "planar": set(), "series": set(), "points": [], "scene": {}}
    for ch in chunks:
        path = ch.entity_path
        top, _, rest = path.lstrip("/").partition("/")
        if top == "noise":
            f["sensors"].add(path)
        elif top in ("plane", "states") and rest:
            f["planar" if top == "plane" else "series"].add(rest.split("/")[0])
            if top == "plane" and not ch.is_static and not path.endswith("/now"):
                col = ch.to_record_batch().column("LineStrips2D:strips").to_pylist()
                f["points"].extend(pt for row in col for strip in row or [] for pt in strip)
        elif path == "/__properties/run":
            b = ch.to_record_batch()
            if {"objects", "roles"} <= set(b.schema.names):
                f["scene"] = dict(zip(b.column("objects").to_pylist()[-1], b.column("roles").to_pylist()[-1]))
    return f


def _unescape(part: str) -> str:
    """An entity path part as the name it was escaped from (`esc`), for the usual escapes (\\x -> x)."""
    return re.sub(r"\\(.)", r"\1", part)


def convert(path: Path, out: Path | None = None, err: TextIO | None = None) -> Path:
    """FILE -> .rrd with messages for the user (on `err`, default stderr); raises ValueError with a
    clear reason. An .rrd FILE is returned as it is unless `out` asks for a copy elsewhere.
    Default `out`: FILE.rrd next to a user's run, in the cache for a shipped sample
    (`recording.output_dir`), so the repository's samples folder gets no stray file."""
    from scc_net.record import recording as recmod

    err = err or sys.stderr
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
    out = Path(out) if out is not None else recmod.output_dir(path) / (path.stem + ".rrd")
    to_rerun(rec, out)
    print(f"scc-net view: wrote {out} ({rec.complete_slots} slots)", file=err)
    return out
