"""Codec schemes by name (`registry`) -> one codec per sensor.

Both `scc-net sim` and the emulator's services build their codecs here, so a scheme
means the same thing in-process and over Zenoh.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from scc_net.codecs import registry
from scc_net.codecs.classical import make_codec
from scc_net.codecs.linear import Uncompressed
from scc_net.codecs.models import load, model_path
from scc_net.core.codec import Codec
from scc_net.core.diskcache import cached_arrays
from scc_net.core.plugins import user_class
from scc_net.core.policy import Fixed
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import Scenario, dumps
from scc_net.core.seeds import PCA_FIT_SEED
from scc_net.core.sim import System, rollout

# PCA is fitted once per scenario on uncompressed trajectories of a reserved seed,
# so the codec is a fixed object, like a trained model, whatever the run seed.
PCA_FIT_EPISODES = 16
_PCA_CACHE: dict[str, list[np.ndarray]] = {}


def pca_fit_data(scn: Scenario) -> list[np.ndarray]:
    """Each sensor's uncompressed observations (N, n_y) from the fixed fitting seed (cached in memory and on disk)."""
    key = dumps(scn)
    if key not in _PCA_CACHE:
        from scc_net.codecs import linear
        from scc_net.core import codec, kalman, plant, policy, rng, rows, scenario, sim

        _PCA_CACHE[key] = cached_arrays("pca-fit", (key, PCA_FIT_SEED, PCA_FIT_EPISODES), lambda: _collect_uc(scn),
                                        code=(sys.modules[__name__], codec, linear, kalman, plant, policy, rng, rows,
                                              scenario, sim))
    return _PCA_CACHE[key]


def _collect_uc(scn: Scenario) -> list[np.ndarray]:
    sys_ = System(scn, [Uncompressed(s.n_y) for s in scn.sensors], budget=0.0)
    tapes = draw_tapes(scn, PCA_FIT_SEED, PCA_FIT_EPISODES, scn.slots)
    ro = rollout(sys_, Fixed(0, scn.S), tapes, scn.slots, hash_codewords=False, record=True)
    y = ro.traj["y"].reshape(-1, ro.traj["y"].shape[-1])
    bounds = np.cumsum([0] + [s.n_y for s in scn.sensors])
    return [y[:, a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def codecs_for(scheme: str, scn: Scenario, models: Path | str | None = None) -> list[Codec]:
    """One codec per sensor; learned schemes load <models>/<scenario>/<scheme>/s<k>.pt (default: models/)."""
    return [codec_for(scheme, scn, s, models) for s in range(scn.S)]


def codec_for(scheme: str, scn: Scenario, s: int, models: Path | str | None = None) -> Codec:
    """The codec of sensor s alone (what a sensor service runs: it builds nobody else's)."""
    kind = registry.kind(scheme)
    if kind == "user":
        return user_class(scheme, Codec, "scheme")(scn, s)
    if kind == "learned":
        return load(model_path(models, scn.name, scheme, s), scn, s)[0]
    kw = {"fit_data": pca_fit_data(scn)} if scheme == "pca" else {}
    return make_codec(scheme, scn, s, **kw)
