"""Named random streams and the exogenous noise tapes of an episode.

Every random source draws from its own stream, keyed by (run seed, stream name,
episode index). A service that owns a source (the plant, a link) rebuilds exactly
the numbers the in-process simulator uses, and episode e of a batch equals
episode e run alone.

Stream names: "plant/initial" (random headings), "plant/initial/cov" (x0_cov), "plant/process", "sensor/<s>/noise",
"sensor/<s>/state", "link/<s>/loss", "fault/<s>" (fault injection).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from scc_net.core.scenario import Scenario


def stream(seed: int, name: str, episode: int = 0) -> np.random.Generator:
    """The generator of one named source in one episode."""
    if seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed}")
    key = zlib.crc32(name.encode())
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(key, episode))))


def initial_state(scn: Scenario, seed: int, episode: int) -> np.ndarray:
    """x_0: each object's x0, a random heading for those with a `speed` (the paper's random-unit velocity,
    [0, 0, cos φ, sin φ] with φ uniform), and x0_cov's Gaussian spread."""
    x = np.concatenate([o.x0 for o in scn.objects])
    plant = scn.plant()
    headed = [(o, sl) for o, sl in zip(scn.objects, plant.slices) if o.speed is not None]
    if headed:
        phi = stream(seed, "plant/initial", episode).uniform(0.0, 2 * np.pi, len(headed))
        for (o, sl), p in zip(headed, phi):
            x[sl.start + 2:sl.start + 4] = (o.speed * np.cos(p), o.speed * np.sin(p))
    if any(o.x0_cov.any() for o in scn.objects):
        L = _sqrt_psd(sla.block_diag(*(o.x0_cov for o in scn.objects)))
        x = x + L @ stream(seed, "plant/initial/cov", episode).standard_normal(len(x))
    return x


def _sqrt_psd(M: np.ndarray) -> np.ndarray:
    """L with L Lᵀ = M for a symmetric positive semi-definite M (Cholesky needs definite)."""
    lam, U = np.linalg.eigh(M)
    return U * np.sqrt(np.clip(lam, 0.0, None))


def noise_factor(scn: Scenario) -> np.ndarray:
    """What turns standard normals into v ~ N(0, W): sqrt of a diagonal W's entries, as a vector (for
    W = q I exactly sqrt(q) times them), or a full W's square root, as a matrix."""
    W = scn.plant().Q
    if np.count_nonzero(W - np.diag(np.diag(W))) == 0:
        return np.sqrt(np.diag(W))
    return _sqrt_psd(W)


def process_noise(scn: Scenario, seed: int, episode: int, slots: int, factor: np.ndarray) -> np.ndarray:
    """(slots, n_x) v_t ~ N(0, W), with `factor` = `noise_factor(scn)` (computed once for all episodes)."""
    n = stream(seed, "plant/process", episode).standard_normal((slots, scn.n_x))
    return n * factor if factor.ndim == 1 else n @ factor.T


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

    x0: np.ndarray  # (E, n_x)
    v: np.ndarray  # (E, T, n_x) process noise, v_t ~ N(0, W)
    n: list[np.ndarray]  # per sensor (E, T, n_y) standard normal
    bad: np.ndarray  # (E, T, S) bool
    lost: np.ndarray  # (E, T, S) bool, link impairments

    @property
    def episodes(self) -> int:
        return self.x0.shape[0]


def draw_tapes(scn: Scenario, seed: int, episodes: int, slots: int, first_episode: int = 0) -> Tapes:
    eps = range(first_episode, first_episode + episodes)
    factor = noise_factor(scn)
    return Tapes(
        x0=np.stack([initial_state(scn, seed, e) for e in eps]),
        v=np.stack([process_noise(scn, seed, e, slots, factor) for e in eps]),
        n=[
            np.stack([stream(seed, f"sensor/{s}/noise", e).standard_normal((slots, sen.n_y)) for e in eps])
            for s, sen in enumerate(scn.sensors)
        ],
        bad=np.stack([noise_states(scn, seed, e, slots) for e in eps]),
        lost=np.stack([link_losses(scn, seed, e, slots) for e in eps]),
    )
