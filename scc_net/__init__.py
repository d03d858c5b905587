"""scc-net: emulator and training toolkit for semantic communication in closed-loop SCC systems.

The public surface: what the README's examples and users' `package.module:ClassName` plug-ins import,
`from scc_net import Codec, Scenario, ...`. It stays put when the modules behind it move. Each name is
loaded on first use, so `import scc_net` (and the `scc-net` command before it starts the services' fork
server) does not pay for torch.

The subpackages, one way down: cli -> study -> record -> emulator -> rate -> codecs -> core
(`pyproject.toml`'s import-linter contract; `lint-imports` checks it).
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {  # name -> (module, attribute)
    "Scenario": ("scc_net.core.scenario", "Scenario"),
    "ScenarioError": ("scc_net.core.scenario", "ScenarioError"),
    "load_scenario": ("scc_net.core.scenario", "load"),
    "MAX_BITS": ("scc_net.core.scenario", "MAX_BITS"),
    "System": ("scc_net.core.sim", "System"),
    "simulate": ("scc_net.core.sim", "evaluate"),
    "rollout": ("scc_net.core.sim", "rollout"),
    "draw_tapes": ("scc_net.core.rng", "draw_tapes"),
    "Codec": ("scc_net.core.codec", "Codec"),
    "Decoded": ("scc_net.core.kalman", "Decoded"),
    "RatePolicy": ("scc_net.core.policy", "RatePolicy"),
    "PolicyObs": ("scc_net.core.policy", "PolicyObs"),
    "Fixed": ("scc_net.core.policy", "Fixed"),
    "BudgetGuard": ("scc_net.rate.policies", "BudgetGuard"),
    "diffuse": ("scc_net.rate.policies", "diffuse"),
    "mv": ("scc_net.core.plant", "mv"),
    "gauss_quantize": ("scc_net.core.quantize", "gauss_quantize"),
    "gauss_dequantize": ("scc_net.core.quantize", "gauss_dequantize"),
    "gauss_tables": ("scc_net.core.quantize", "gauss_tables"),
    "codecs_for": ("scc_net.codecs.schemes", "codecs_for"),
    "make_policy": ("scc_net.rate.policies", "make_policy"),
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    try:
        module, attr = _PUBLIC[name]
    except KeyError:
        raise AttributeError(f"module 'scc_net' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])
