"""Named random streams and the exogenous noise tapes of an episode.

Every random source draws from its own stream, keyed by (run seed, stream name,
episode index). A service that owns a source (the plant, a link) rebuilds exactly
the numbers the in-process simulator uses, and episode e of a batch equals
episode e run alone.

Stream names: "plant/initial", "plant/process", "sensor/<s>/noise",
"sensor/<s>/state", "link/<s>/loss", "fault/<s>" (fault injection).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from scc_net.core.plant import N_X
from scc_net.core.scenario import Scenario


def stream(seed: int, name: str, episode: int = 0) -> np.random.Generator:
    """The generator of one named source in one episode."""
    if seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed}")
    key = zlib.crc32(name.encode())
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(key, episode))))


def initial_state(scn: Scenario, seed: int, episode: int) -> np.ndarray:
    """x_0 = [0, 0, v_ctl, 0, 0, v_unctl]; random-unit speeds have a uniform heading."""
    if scn.velocity == "fixed":
        v_ctl, v_unctl = scn.v_ctl, scn.v_unctl
    else:
        phi = stream(seed, "plant/initial", episode).uniform(0.0, 2 * np.pi, 2)
        v_ctl, v_unctl = (np.cos(phi[0]), np.sin(phi[0])), (np.cos(phi[1]), np.sin(phi[1]))
    return np.array([0.0, 0.0, *v_ctl, 0.0, 0.0, *v_unctl])


def noise_states(scn: Scenario, seed: int, episode: int, slots: int) -> np.ndarray:
    """(slots, S) bool, True where sensor s is in the bad state at slot t."""
    if scn.noise.model == "schedule":
        return scn.schedule(slots)
    out = np.empty((slots, scn.S), dtype=bool)
    for s in range(scn.S):
        u = stream(seed, f"sensor/{s}/state", episode).random(slots)
        bad = u[0] < 0.5  # start from the chain's stationary law (1/2, 1/2)
        for t in range(slots):
            if t > 0 and u[t] >= scn.noise.stay:
                bad = not bad
            out[t, s] = bad
    return out


def link_losses(scn: Scenario, seed: int, episode: int, slots: int) -> np.ndarray:
    """(slots, S) bool, True where link s loses slot t's codeword (Bernoulli or Gilbert-Elliott)."""
    out = np.zeros((slots, scn.S), dtype=bool)
    for s, sen in enumerate(scn.sensors):
        ln = sen.link
        if ln.loss == "none":
            continue
        u = stream(seed, f"link/{s}/loss", episode).random((slots, 2))
        if ln.loss == "bernoulli":
            out[:, s] = u[:, 0] < ln.p
            continue
        bad = False  # Gilbert-Elliott: start in the good state
        for t in range(slots):
            if t > 0:
                bad = u[t, 1] >= ln.p_bg if bad else u[t, 1] < ln.p_gb
            out[t, s] = u[t, 0] < (ln.loss_bad if bad else ln.loss_good)
    return out


@dataclass
class Tapes:
    """All exogenous randomness of E episodes of T slots (numpy float64)."""

    x0: np.ndarray  # (E, 8)
    v: np.ndarray  # (E, T, 8) process noise, already scaled by sqrt(q)
    n: list[np.ndarray]  # per sensor (E, T, n_y) standard normal
    bad: np.ndarray  # (E, T, S) bool
    lost: np.ndarray  # (E, T, S) bool, link impairments

    @property
    def episodes(self) -> int:
        return self.x0.shape[0]


def draw_tapes(scn: Scenario, seed: int, episodes: int, slots: int, first_episode: int = 0) -> Tapes:
    eps = range(first_episode, first_episode + episodes)
    sq = np.sqrt(scn.process_noise)
    return Tapes(
        x0=np.stack([initial_state(scn, seed, e) for e in eps]),
        v=np.stack([sq * stream(seed, "plant/process", e).standard_normal((slots, N_X)) for e in eps]),
        n=[
            np.stack([stream(seed, f"sensor/{s}/noise", e).standard_normal((slots, sen.n_y)) for e in eps])
            for s, sen in enumerate(scn.sensors)
        ],
        bad=np.stack([noise_states(scn, seed, e, slots) for e in eps]),
        lost=np.stack([link_losses(scn, seed, e, slots) for e in eps]),
    )
