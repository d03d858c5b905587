"""A scheme and a policy by name -> a ready `System` and `RatePolicy` (what `sim`, `run` and `reproduce` start from).

Above both `schemes` (codecs) and `agent` (trained agents), so neither has to import the other.
"""
from __future__ import annotations

from pathlib import Path

from scc_net.codecs.schemes import codecs_for
from scc_net.core.plugins import user_class
from scc_net.core.policy import RatePolicy
from scc_net.core.scenario import Scenario
from scc_net.core.sim import System
from scc_net.rate import registry
from scc_net.rate.agent import load_policy
from scc_net.rate.policies import make_policy


def resolve_policy(
    scn: Scenario, policy: str | None, rate: int | None, budget: float | None,
    models: Path | str | None = None, horizon: int | None = None, codecs: list | None = None,
) -> tuple[RatePolicy, float]:
    """The rate policy and the budget R its virtual queue is measured against.

    --rate alone means `fixed`, --budget alone `equal`; a fixed rate without a
    budget is its own budget (V stays 0). A policy `package.module:ClassName` is a
    user's `RatePolicy`, constructed as ClassName(scenario, budget, horizon).
    """
    if policy is None:
        policy = "equal" if budget is not None and rate is None else "fixed"
    if policy == "fixed" and rate is None:
        rate = 2
    kind = registry.kind(policy)
    if kind != "built-in" and budget is None:
        raise ValueError(f"policy {policy}: needs --budget R (bits per slot, all sensors)")
    if kind == "user":
        pol = user_class(policy, RatePolicy, "policy")(scn, float(budget), horizon or scn.slots)
    elif kind == "agent":
        pol = load_policy(policy, scn, budget, models, horizon, codecs)
    else:
        pol = make_policy(policy, scn, rate, budget, horizon, codecs)
    if budget is None:
        budget = float(sum(s.n_z for s in scn.sensors) * rate) if rate is not None else 0.0
    return pol, float(budget)


def build(scn: Scenario, scheme: str, policy: str | None = None, rate: int | None = None,
          budget: float | None = None, models: Path | str | None = None,
          horizon: int | None = None) -> tuple[System, RatePolicy]:
    codecs = codecs_for(scheme, scn, models)
    pol, R = resolve_policy(scn, policy, rate, budget, models, horizon, codecs)
    return System(scn, codecs, budget=R, control=scheme != "no-control"), pol
