"""Scenarios: TOML files describing the scene of objects, sensors, noise regime and links.

A bad file raises `ScenarioError` naming the key and the expected form; the CLI
prints it without a traceback. `dumps(load(x))` is TOML that `load` accepts back.
"""
from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import tomli_w

from scc_net.core import scene
from scc_net.core.plant import Object, Plant
from scc_net.core.schema import ScenarioError, at_most, finite, no_extra, positive, prob, take

PRESETS = ("paper-single", "paper-multi", "cartpole", "cartpole-one-sensor", "crossing")
MAX_BITS = 6  # bits per latent element, r in 0..6 (paper)
# Largest |C| entry: y = C x and the filter's C P Cᵀ stay far from float64 overflow (the paper's are 0.2).
C_MAX = 1e6
# Upper limits on the keys that size arrays, so that a scenario too big for memory is refused by its key
# rather than by torch failing to allocate. Sized against a 24 GiB machine:
# sensors[i].n_y (C's rows): dpcm holds (B, n_y, n_y) float64 per sensor and slot, 8 MB an episode at 1000,
# 2 GB at the sim's batch of 256; at 4096 a single one would be 32 GiB. (uc's 64 n_y bits must also fit the
# wire's 16-bit count: n_y <= 1023.)
MAX_N_Y = 1000
# sensors: in `run` each is a process (about 20 MB of its own, forked from the zygote) with a Zenoh session on
# the launcher's router, and the sim holds a codec each (dpcm: 7 (n_y, n_y) matrices); 256 are about 5 GB.
MAX_SENSORS = 256
# slots (also --slots, and the noise schedule's total): the plant draws an episode's noise up front,
# (slots, n_x + Σ n_y) float64, 0.7 GB for 10⁶ slots at paper-multi's Σ n_y = 80; the sim holds --batch of them.
MAX_SLOTS = 1_000_000
# link.delay: the fusion keeps the last `delay` slots' decoded observations of every sensor, (B, n_y) each
# (and dpcm's (B, n_y, n_y) precisions), and re-fuses them every slot.
MAX_DELAY = 1000


@dataclass(frozen=True)
class Link:
    """Per-link impairments applied by the link shim (seeded)."""

    loss: str = "none"  # none | bernoulli | gilbert-elliott
    p: float = 0.0  # bernoulli loss probability
    p_gb: float = 0.0  # Gilbert-Elliott: good -> bad
    p_bg: float = 1.0  # Gilbert-Elliott: bad -> good
    loss_good: float = 0.0
    loss_bad: float = 1.0
    delay: int = 0  # slots


@dataclass(frozen=True, eq=False)
class Sensor:
    C: np.ndarray  # (n_y, n_x): y = C x + w
    n_z: int
    link: Link = field(default_factory=Link)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sensor) and (self.n_z, self.link) == (other.n_z, other.link) and np.array_equal(self.C, other.C)

    @property
    def n_y(self) -> int:
        return self.C.shape[0]


@dataclass(frozen=True)
class Noise:
    """W_t^s = good·I or bad·I, from a two-state Markov chain or a fixed schedule."""

    model: str  # markov | schedule
    good: float
    bad: float
    stay: float = 0.9
    segments: tuple[tuple[int, tuple[bool, ...]], ...] = ()  # (slots, bad per sensor)


@dataclass(frozen=True)
class Scenario:
    name: str
    slots: int
    dt: float
    sigma0: float
    objects: tuple[Object, ...]
    noise: Noise
    sensors: tuple[Sensor, ...]
    source: dict = field(repr=False, compare=False)  # the parsed TOML, for `dumps`
    # The fusion tells the sensors each slot what it decoded, so predictive codes code against its own prior
    # and the multi-sensor fusion is exact (`codecs.Codec.downlink`); off in the paper.
    downlink: bool = False
    # The fusion's zoom out (with the downlink): after a slot in which a sensor's coefficient fell in an outer
    # cell of its quantizer, Σ_t|t is multiplied by `zoom`, so every encoder's cells widen with the prior it
    # codes against; 1: off (the paper).
    zoom: float = 1.0

    @property
    def S(self) -> int:
        return len(self.sensors)

    @property
    def n_x(self) -> int:
        return sum(o.n for o in self.objects)

    @functools.cached_property
    def _joint(self) -> Plant:  # in the instance's __dict__, not a field: not compared, hashed or fingerprinted
        return Plant(self.objects, self.dt)

    def plant(self) -> Plant:
        """The objects joined (`core.plant.Plant`), built once per scenario."""
        return self._joint

    def schedule(self, slots: int) -> np.ndarray:
        """(slots, S) bool: bad state per slot for the schedule model, cycled past its end."""
        rows = [np.tile(np.array(bad, dtype=bool), (n, 1)) for n, bad in self.noise.segments]
        table = np.concatenate(rows, axis=0)
        return table[np.arange(slots) % len(table)]


# ---------------------------------------------------------------- parsing


def _parse_link(d: dict, where: str) -> Link:
    if not isinstance(d, dict):
        raise ScenarioError(f"{where[:-1]}: expected a table, got {d!r}")
    no_extra(d, {"loss", "p", "p_gb", "p_bg", "loss_good", "loss_bad", "delay"}, where)
    loss = take(d, "loss", where, str, "none")
    if loss not in ("none", "bernoulli", "gilbert-elliott"):
        raise ScenarioError(f"{where}loss: expected one of none, bernoulli, gilbert-elliott, got {loss!r}")
    probs = {k: prob(take(d, k, where, float, getattr(Link, k)), k, where) for k in ("p", "p_gb", "p_bg", "loss_good", "loss_bad")}
    delay = take(d, "delay", where, int, 0)
    if delay < 0:
        raise ScenarioError(f"{where}delay: expected a non-negative number of slots, got {delay!r}")
    at_most(delay, MAX_DELAY, "delay", where)
    return Link(loss=loss, delay=delay, **probs)


def _parse_sensor(d: dict, i: int, plant: Plant) -> Sensor:
    where = f"sensors[{i}]."
    if not isinstance(d, dict):
        raise ScenarioError(f"sensors[{i}]: expected a table, got {d!r}")
    no_extra(d, {"C", "c_seed", "n_y", "sees", "n_z", "link"}, where)
    n_z = take(d, "n_z", where, int)
    if n_z < 1:
        raise ScenarioError(f"{where}n_z: expected a positive integer, got {n_z!r}")
    if "C" in d and "c_seed" in d:
        raise ScenarioError(f"{where}C: give either C (a list of rows) or c_seed, not both")
    n_x = plant.n_x
    if "C" in d:
        rows = d["C"]
        if (
            not isinstance(rows, list)
            or not rows
            or not all(isinstance(r, list) and len(r) == n_x for r in rows)
            or not all(finite(a, C_MAX) for r in rows for a in r)
        ):
            raise ScenarioError(f"{where}C: expected a non-empty list of rows, each a list of {n_x} finite numbers "
                                f"of magnitude at most {C_MAX:g} (y = C x, objects in file order)")
        at_most(len(rows), MAX_N_Y, "C", where, " rows")
        for k in ("n_y", "sees"):
            if k in d:
                raise ScenarioError(f"{where}{k}: only used with c_seed, not with an explicit C")
        C = np.array(rows, dtype=float)
    else:
        seed = take(d, "c_seed", where, int)
        if seed < 0:
            raise ScenarioError(f"{where}c_seed: expected a non-negative integer, got {seed!r}")
        n_y = take(d, "n_y", where, int)
        if n_y < 1:
            raise ScenarioError(f"{where}n_y: expected a positive integer, got {n_y!r}")
        at_most(n_y, MAX_N_Y, "n_y", where)
        C = draw_C(seed, n_y, scene.columns(plant, d.get("sees", "both"), where))
    if n_z > C.shape[0]:
        raise ScenarioError(f"{where}n_z: expected at most n_y = {C.shape[0]}, got {n_z}")
    link = _parse_link(d.get("link", {}), where + "link.")
    return Sensor(C=C, n_z=n_z, link=link)


def draw_C(seed: int, n_y: int, seen: np.ndarray) -> np.ndarray:
    """C (n_y, n_x) with entries uniform in [-0.2, 0.2] (paper) on the states in `seen` (bool), 0 elsewhere."""
    C = np.random.default_rng(seed).uniform(-0.2, 0.2, (n_y, len(seen)))
    C[:, ~seen] = 0.0
    return C


def _parse_noise(d: dict, n_sensors: int) -> Noise:
    where = "noise."
    if not isinstance(d, dict):
        raise ScenarioError(f"noise: expected a table, got {d!r}")
    no_extra(d, {"model", "good", "bad", "stay", "segments"}, where)
    model = take(d, "model", where, str)
    good = positive(take(d, "good", where, float), "good", where)
    bad = positive(take(d, "bad", where, float), "bad", where)
    if model == "markov":
        if "segments" in d:
            raise ScenarioError("noise.segments: only used with model = \"schedule\"")
        return Noise("markov", good, bad, stay=prob(take(d, "stay", where, float, 0.9), "stay", where))
    if model != "schedule":
        raise ScenarioError(f"noise.model: expected \"markov\" or \"schedule\", got {model!r}")
    segs = take(d, "segments", where, list)
    if not segs:
        raise ScenarioError("noise.segments: expected a non-empty list of {slots = N, states = [...]} tables")
    out, total = [], 0
    for j, seg in enumerate(segs):
        w = f"noise.segments[{j}]."
        if not isinstance(seg, dict):
            raise ScenarioError(f"noise.segments[{j}]: expected a table {{slots = N, states = [...]}}, got {seg!r}")
        no_extra(seg, {"slots", "states"}, w)
        n = take(seg, "slots", w, int)
        if n < 1:
            raise ScenarioError(f"{w}slots: expected a positive integer, got {n!r}")
        total += n  # the whole table is built, so its total counts
        at_most(total, MAX_SLOTS, "slots", w, " slots in all segments up to this one")
        states = take(seg, "states", w, list)
        if len(states) != n_sensors or any(s not in ("good", "bad") for s in states):
            raise ScenarioError(f'{w}states: expected {n_sensors} entries, each "good" or "bad", got {states!r}')
        out.append((n, tuple(s == "bad" for s in states)))
    return Noise("schedule", good, bad, segments=tuple(out))


def parse(doc: dict) -> Scenario:
    """Validate a parsed TOML document into a Scenario."""
    no_extra(doc, {"name", "description", "slots", "dt", "sigma0", "objects", "noise", "sensors", "downlink", "zoom",
                   *scene.LEGACY_KEYS}, "")
    name = take(doc, "name", "", str, "custom")
    take(doc, "description", "", str, "")
    slots = take(doc, "slots", "", int, 500)
    if slots < 1:
        raise ScenarioError(f"slots: expected a positive integer, got {slots!r}")
    at_most(slots, MAX_SLOTS, "slots", "")
    dt = positive(take(doc, "dt", "", float, 0.1), "dt", "")
    sigma0 = positive(take(doc, "sigma0", "", float, 1e-4), "sigma0", "")
    if "objects" in doc:
        legacy = [k for k in scene.LEGACY_KEYS if k in doc]
        if legacy:
            raise ScenarioError(f"{legacy[0]}: not used with [[objects]] (each object has its own process_noise, "
                                "Q, R and x0)")
        objects = scene.parse_objects(doc["objects"], dt)
    else:
        objects = scene.paper_objects(doc, dt)
    plant = Plant(objects, dt)

    raw_sensors = take(doc, "sensors", "", list)
    if not raw_sensors:
        raise ScenarioError("sensors: expected at least one [[sensors]] table")
    at_most(len(raw_sensors), MAX_SENSORS, "sensors", "", " [[sensors]] tables")
    sensors = tuple(_parse_sensor(s, i, plant) for i, s in enumerate(raw_sensors))
    scene.check_seen(plant, [s.C for s in sensors])
    noise = _parse_noise(take(doc, "noise", "", dict), len(sensors))
    downlink = take(doc, "downlink", "", bool, False)
    delayed = [i for i, s in enumerate(sensors) if s.link.delay]
    if downlink and delayed:
        raise ScenarioError(f"downlink: needs links without delay (the fusion's prior is each slot's), but "
                            f"sensors[{delayed[0]}].link.delay = {sensors[delayed[0]].link.delay}")
    zoom = take(doc, "zoom", "", float, 1.0)
    if not (math.isfinite(zoom) and zoom >= 1.0):
        raise ScenarioError(f"zoom: expected a number of at least 1 (1: off), got {zoom!r}")
    if zoom > 1.0 and not downlink:
        raise ScenarioError("zoom: needs downlink = true (the encoders widen their cells with the fusion's prior, "
                            "which only the downlink brings them)")
    scn = Scenario(name=name, slots=slots, dt=dt, sigma0=sigma0, objects=objects, noise=noise, sensors=sensors,
                   source=doc, downlink=downlink, zoom=zoom)
    scn.__dict__["_joint"] = plant  # the one the checks above built
    return scn


def preset_text(name: str) -> str:
    return resources.files("scc_net.core").joinpath("presets", f"{name}.toml").read_text()


def load(name_or_path: str | Path) -> Scenario:
    """A preset by name, or a TOML file by path."""
    s = str(name_or_path)
    if s in PRESETS:
        text, origin = preset_text(s), f"preset {s}"
    else:
        p = Path(s)
        if not p.is_file():
            raise ScenarioError(f"scenario {s!r}: neither a preset ({', '.join(PRESETS)}) nor a readable file")
        text, origin = _read_utf8(p), str(p)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{origin}: not valid TOML ({e})") from None
    return parse(doc)


def _read_utf8(p: Path) -> str:
    """The file's text: TOML is UTF-8 whatever the locale says."""
    try:
        return p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{p}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start}); "
                            "TOML files are UTF-8") from None


def dumps(scn: Scenario) -> str:
    """TOML that `load` accepts back."""
    return tomli_w.dumps(scn.source)
