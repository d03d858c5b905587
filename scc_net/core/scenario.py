"""Scenarios: TOML files describing plant, sensors, noise regime and links.

A bad file raises `ScenarioError` naming the key and the expected form; the CLI
prints it without a traceback. `dumps(load(x))` is TOML that `load` accepts back.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from scc_net.core.plant import N_X, N_X_CTL, Plant

PRESETS = ("paper-single", "paper-multi")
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
# (slots, 8 + Σ n_y) float64, 0.7 GB for 10⁶ slots at paper-multi's Σ n_y = 80; the sim holds --batch of them.
MAX_SLOTS = 1_000_000
# link.delay: the fusion keeps the last `delay` slots' decoded observations of every sensor, (B, n_y) each
# (and dpcm's (B, n_y, n_y) precisions), and re-fuses them every slot.
MAX_DELAY = 1000


class ScenarioError(ValueError):
    """A scenario file or value that does not fit the schema."""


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
    C: np.ndarray  # (n_y, 8): y = C x + w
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
    process_noise: float
    sigma0: float
    q_goal: float
    r_goal: float
    velocity: str  # random-unit | fixed
    v_ctl: tuple[float, float]
    v_unctl: tuple[float, float]
    noise: Noise
    sensors: tuple[Sensor, ...]
    source: dict = field(repr=False, compare=False)  # the parsed TOML, for `dumps`
    # The fusion tells the sensors each slot what it decoded, so predictive codes code against its own prior
    # and the multi-sensor fusion is exact (`codecs.Codec.downlink`); off in the paper.
    downlink: bool = False

    @property
    def S(self) -> int:
        return len(self.sensors)

    def plant(self) -> Plant:
        return Plant(self.dt, self.process_noise, self.q_goal, self.r_goal)

    def schedule(self, slots: int) -> np.ndarray:
        """(slots, S) bool: bad state per slot for the schedule model, cycled past its end."""
        rows = [np.tile(np.array(bad, dtype=bool), (n, 1)) for n, bad in self.noise.segments]
        table = np.concatenate(rows, axis=0)
        return table[np.arange(slots) % len(table)]


# ---------------------------------------------------------------- validation helpers

_MISSING = object()


def _take(d: dict, key: str, where: str, kind: type | tuple, default: Any = _MISSING) -> Any:
    if key not in d:
        if default is _MISSING:
            raise ScenarioError(f"{where}{key}: missing (expected {_kind_name(kind)})")
        return default
    v = d[key]
    ok = isinstance(v, kind) and not (isinstance(v, bool) and bool not in _as_tuple(kind))
    if float in _as_tuple(kind) and isinstance(v, int) and not isinstance(v, bool):
        v, ok = float(v), True
    if not ok:
        raise ScenarioError(f"{where}{key}: expected {_kind_name(kind)}, got {v!r}")
    return v


def _as_tuple(kind: type | tuple) -> tuple:
    return kind if isinstance(kind, tuple) else (kind,)


def _kind_name(kind: type | tuple) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a table", bool: "true/false"}
    return " or ".join(names.get(k, k.__name__) for k in _as_tuple(kind))


def _no_extra(d: dict, allowed: set[str], where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise ScenarioError(f"{where}{extra[0]}: unknown key (expected one of: {', '.join(sorted(allowed))})")


def _positive(v: float, key: str, where: str, strict: bool = True) -> float:
    if not math.isfinite(v) or v < 0 or (strict and v == 0):
        raise ScenarioError(f"{where}{key}: expected a {'positive' if strict else 'non-negative'} number, got {v!r}")
    return v


def _prob(v: float, key: str, where: str) -> float:
    if not 0.0 <= v <= 1.0:  # also rejects NaN
        raise ScenarioError(f"{where}{key}: expected a probability in [0, 1], got {v!r}")
    return v


def _at_most(v: int, limit: int, key: str, where: str, what: str = "") -> int:
    """A size key within its limit from memory (MAX_N_Y and the others above)."""
    if v > limit:
        raise ScenarioError(f"{where}{key}: expected at most {limit}{what} (a limit from memory), got {v!r}")
    return v


def _finite(a: Any, bound: float = math.inf) -> bool:
    """A real number (not a bool), finite, of magnitude at most `bound`. TOML has nan and inf."""
    return isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) and abs(a) <= bound


def _pair(d: dict, key: str, where: str) -> tuple[float, float]:
    v = _take(d, key, where, list)
    if len(v) != 2 or not all(_finite(a) for a in v):
        raise ScenarioError(f"{where}{key}: expected a list of 2 finite numbers [v_x, v_y], got {v!r}")
    return float(v[0]), float(v[1])


# ---------------------------------------------------------------- parsing


def _parse_link(d: dict, where: str) -> Link:
    if not isinstance(d, dict):
        raise ScenarioError(f"{where[:-1]}: expected a table, got {d!r}")
    _no_extra(d, {"loss", "p", "p_gb", "p_bg", "loss_good", "loss_bad", "delay"}, where)
    loss = _take(d, "loss", where, str, "none")
    if loss not in ("none", "bernoulli", "gilbert-elliott"):
        raise ScenarioError(f"{where}loss: expected one of none, bernoulli, gilbert-elliott, got {loss!r}")
    probs = {k: _prob(_take(d, k, where, float, getattr(Link, k)), k, where) for k in ("p", "p_gb", "p_bg", "loss_good", "loss_bad")}
    delay = _take(d, "delay", where, int, 0)
    if delay < 0:
        raise ScenarioError(f"{where}delay: expected a non-negative number of slots, got {delay!r}")
    _at_most(delay, MAX_DELAY, "delay", where)
    return Link(loss=loss, delay=delay, **probs)


def _parse_sensor(d: dict, i: int) -> Sensor:
    where = f"sensors[{i}]."
    if not isinstance(d, dict):
        raise ScenarioError(f"sensors[{i}]: expected a table, got {d!r}")
    _no_extra(d, {"C", "c_seed", "n_y", "sees", "n_z", "link"}, where)
    n_z = _take(d, "n_z", where, int)
    if n_z < 1:
        raise ScenarioError(f"{where}n_z: expected a positive integer, got {n_z!r}")
    if "C" in d and "c_seed" in d:
        raise ScenarioError(f"{where}C: give either C (a list of rows) or c_seed, not both")
    if "C" in d:
        rows = d["C"]
        if (
            not isinstance(rows, list)
            or not rows
            or not all(isinstance(r, list) and len(r) == N_X for r in rows)
            or not all(_finite(a, C_MAX) for r in rows for a in r)
        ):
            raise ScenarioError(f"{where}C: expected a non-empty list of rows, each a list of {N_X} finite numbers "
                                f"of magnitude at most {C_MAX:g} (y = C x)")
        _at_most(len(rows), MAX_N_Y, "C", where, " rows")
        for k in ("n_y", "sees"):
            if k in d:
                raise ScenarioError(f"{where}{k}: only used with c_seed, not with an explicit C")
        C = np.array(rows, dtype=float)
    else:
        seed = _take(d, "c_seed", where, int)
        if seed < 0:
            raise ScenarioError(f"{where}c_seed: expected a non-negative integer, got {seed!r}")
        n_y = _take(d, "n_y", where, int)
        if n_y < 1:
            raise ScenarioError(f"{where}n_y: expected a positive integer, got {n_y!r}")
        _at_most(n_y, MAX_N_Y, "n_y", where)
        sees = _take(d, "sees", where, str, "both")
        if sees not in ("both", "ctl", "unctl"):
            raise ScenarioError(f"{where}sees: expected one of both, ctl, unctl, got {sees!r}")
        C = draw_C(seed, n_y, sees)
    if n_z > C.shape[0]:
        raise ScenarioError(f"{where}n_z: expected at most n_y = {C.shape[0]}, got {n_z}")
    link = _parse_link(d.get("link", {}), where + "link.")
    return Sensor(C=C, n_z=n_z, link=link)


def draw_C(seed: int, n_y: int, sees: str = "both") -> np.ndarray:
    """C with entries uniform in [-0.2, 0.2] (paper); 'ctl'/'unctl' zero the other vehicle's columns."""
    C = np.random.default_rng(seed).uniform(-0.2, 0.2, (n_y, N_X))
    if sees == "ctl":
        C[:, N_X_CTL:] = 0.0
    elif sees == "unctl":
        C[:, :N_X_CTL] = 0.0
    return C


def _parse_noise(d: dict, n_sensors: int) -> Noise:
    where = "noise."
    if not isinstance(d, dict):
        raise ScenarioError(f"noise: expected a table, got {d!r}")
    _no_extra(d, {"model", "good", "bad", "stay", "segments"}, where)
    model = _take(d, "model", where, str)
    good = _positive(_take(d, "good", where, float), "good", where)
    bad = _positive(_take(d, "bad", where, float), "bad", where)
    if model == "markov":
        if "segments" in d:
            raise ScenarioError("noise.segments: only used with model = \"schedule\"")
        return Noise("markov", good, bad, stay=_prob(_take(d, "stay", where, float, 0.9), "stay", where))
    if model != "schedule":
        raise ScenarioError(f"noise.model: expected \"markov\" or \"schedule\", got {model!r}")
    segs = _take(d, "segments", where, list)
    if not segs:
        raise ScenarioError("noise.segments: expected a non-empty list of {slots = N, states = [...]} tables")
    out, total = [], 0
    for j, seg in enumerate(segs):
        w = f"noise.segments[{j}]."
        if not isinstance(seg, dict):
            raise ScenarioError(f"noise.segments[{j}]: expected a table {{slots = N, states = [...]}}, got {seg!r}")
        _no_extra(seg, {"slots", "states"}, w)
        n = _take(seg, "slots", w, int)
        if n < 1:
            raise ScenarioError(f"{w}slots: expected a positive integer, got {n!r}")
        total += n  # the whole table is built, so its total counts
        _at_most(total, MAX_SLOTS, "slots", w, " slots in all segments up to this one")
        states = _take(seg, "states", w, list)
        if len(states) != n_sensors or any(s not in ("good", "bad") for s in states):
            raise ScenarioError(f'{w}states: expected {n_sensors} entries, each "good" or "bad", got {states!r}')
        out.append((n, tuple(s == "bad" for s in states)))
    return Noise("schedule", good, bad, segments=tuple(out))


def parse(doc: dict) -> Scenario:
    """Validate a parsed TOML document into a Scenario."""
    _no_extra(
        doc,
        {"name", "description", "slots", "dt", "process_noise", "sigma0", "q_goal", "r_goal", "initial", "noise", "sensors",
         "downlink"},
        "",
    )
    name = _take(doc, "name", "", str, "custom")
    _take(doc, "description", "", str, "")
    slots = _take(doc, "slots", "", int, 500)
    if slots < 1:
        raise ScenarioError(f"slots: expected a positive integer, got {slots!r}")
    _at_most(slots, MAX_SLOTS, "slots", "")
    dt = _positive(_take(doc, "dt", "", float, 0.1), "dt", "")
    q = _positive(_take(doc, "process_noise", "", float, 1.0), "process_noise", "")
    sigma0 = _positive(_take(doc, "sigma0", "", float, 1e-4), "sigma0", "")
    q_goal = _positive(_take(doc, "q_goal", "", float, 1.0), "q_goal", "")
    r_goal = _positive(_take(doc, "r_goal", "", float, 1.0), "r_goal", "")

    init = _take(doc, "initial", "", dict, {})
    _no_extra(init, {"velocity", "v_ctl", "v_unctl"}, "initial.")
    velocity = _take(init, "velocity", "initial.", str, "random-unit")
    if velocity == "fixed":
        v_ctl, v_unctl = _pair(init, "v_ctl", "initial."), _pair(init, "v_unctl", "initial.")
    elif velocity == "random-unit":
        for k in ("v_ctl", "v_unctl"):
            if k in init:
                raise ScenarioError(f'initial.{k}: only used with velocity = "fixed"')
        v_ctl = v_unctl = (0.0, 0.0)
    else:
        raise ScenarioError(f'initial.velocity: expected "random-unit" or "fixed", got {velocity!r}')

    raw_sensors = _take(doc, "sensors", "", list)
    if not raw_sensors:
        raise ScenarioError("sensors: expected at least one [[sensors]] table")
    _at_most(len(raw_sensors), MAX_SENSORS, "sensors", "", " [[sensors]] tables")
    sensors = tuple(_parse_sensor(s, i) for i, s in enumerate(raw_sensors))
    noise = _parse_noise(_take(doc, "noise", "", dict), len(sensors))
    downlink = _take(doc, "downlink", "", bool, False)
    delayed = [i for i, s in enumerate(sensors) if s.link.delay]
    if downlink and delayed:
        raise ScenarioError(f"downlink: needs links without delay (the fusion's prior is each slot's), but "
                            f"sensors[{delayed[0]}].link.delay = {sensors[delayed[0]].link.delay}")
    return Scenario(
        name=name, slots=slots, dt=dt, process_noise=q, sigma0=sigma0, q_goal=q_goal, r_goal=r_goal,
        velocity=velocity, v_ctl=v_ctl, v_unctl=v_unctl, noise=noise, sensors=sensors, source=doc,
        downlink=downlink,
    )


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
