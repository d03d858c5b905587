"""Schemes and policies by name -> a ready `System` and `RatePolicy`.

Both `scc-net sim` and the emulator's services build their pieces here, so a
scheme means the same thing in-process and over Zenoh.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .codecs import SCHEMES as CLASSICAL
from .codecs import Codec, Uncompressed, make_codec
from .models import LEARNED_SCHEMES, load_scheme
from .policies import Fixed, RatePolicy, make_policy
from .rng import draw_tapes
from .scenario import Scenario, dumps
from .sim import System, rollout

# PCA is fitted once per scenario on uncompressed trajectories from this seed,
# so the codec is a fixed object, like a trained model, whatever the run seed.
PCA_FIT_SEED = 2**31 - 1
PCA_FIT_EPISODES = 16


SCHEMES = CLASSICAL + LEARNED_SCHEMES

_PCA_CACHE: dict[str, list[np.ndarray]] = {}


def pca_fit_data(scn: Scenario) -> list[np.ndarray]:
    """Each sensor's uncompressed observations (N, n_y) from the fixed fitting seed (cached)."""
    key = dumps(scn)
    if key not in _PCA_CACHE:
        _PCA_CACHE[key] = _collect_uc(scn)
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
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: unknown {scheme!r} (expected one of {', '.join(SCHEMES)})")
    if scheme in LEARNED_SCHEMES:
        return list(load_scheme(scheme, scn, models))
    kw = {"fit_data": pca_fit_data(scn)} if scheme == "pca" else {}
    return [make_codec(scheme, scn, s, **kw) for s in range(scn.S)]


def resolve_policy(
    scn: Scenario, policy: str | None, rate: int | None, budget: float | None,
    models: Path | str | None = None, horizon: int | None = None,
) -> tuple[RatePolicy, float]:
    """The rate policy and the budget R its virtual queue is measured against.

    --rate alone means `fixed`, --budget alone `equal`; a fixed rate without a
    budget is its own budget (V stays 0).
    """
    if policy is None:
        policy = "equal" if budget is not None and rate is None else "fixed"
    if policy == "fixed" and rate is None:
        rate = 2
    if policy.startswith("ppo-l"):
        if budget is None:
            raise ValueError(f"policy {policy}: needs --budget R (bits per slot, all sensors)")
        from .ppo import load_policy

        pol = load_policy(policy, scn, budget, models, horizon)
    else:
        pol = make_policy(policy, scn, rate, budget, horizon)
    if budget is None:
        budget = float(sum(s.n_z for s in scn.sensors) * rate) if rate is not None else 0.0
    return pol, float(budget)


def build(scn: Scenario, scheme: str, policy: str | None = None, rate: int | None = None,
          budget: float | None = None, models: Path | str | None = None,
          horizon: int | None = None) -> tuple[System, RatePolicy]:
    pol, R = resolve_policy(scn, policy, rate, budget, models, horizon)
    return System(scn, codecs_for(scheme, scn, models), budget=R, control=scheme != "no-control"), pol


def codec_for(scheme: str, scn: Scenario, s: int, models: Path | str | None = None) -> Codec:
    """The codec of one sensor (what a sensor service, or the fusion for one link, runs)."""
    return codecs_for(scheme, scn, models)[s]
