"""Every rate policy by name: what `--policy` accepts, what `--help` lists, what each name means.

A policy is one of
  built-in  fixed (r bits per element, every sensor, every slot), equal (R split evenly) and greedy-l1..3
            (drift-plus-penalty on a Kalman model of the level's loss), built by `policies.make_policy`
  agent     a trained agent in --models (`agent.load_policy`): ppo-<level>[-<codecs>] (agent.pt), its
            paper-recipe sibling ppo-scratch-…, and bc-… (the same run's clone of its teacher, clone.pt)
  a user's  RatePolicy class `package.module:ClassName`, built as ClassName(scenario, budget, horizon)
"""
from __future__ import annotations

from scc_net.core.levels import LEVELS
from scc_net.core.plugins import is_user_class

GREEDY = {f"greedy-{lv.lower()}": lv for lv in LEVELS}  # name -> the level whose loss it weighs
POLICIES = ("fixed", "equal", *GREEDY)
TEACHERS = ("greedy", "equal")  # the classical allocators a learned agent may start from (--init)
INITS = (*TEACHERS, "none")  # none: the paper's random start
AGENTS = ("ppo-", "bc-")
USER = "package.module:ClassName"
HELP = (f"rate policy: {', '.join(POLICIES)} (drift-plus-penalty on a Kalman model), a trained agent in --models "
        "(ppo-l1..3 over their level's kgru codecs, ppo-l1..3-dpcm over dpcm, ppo-l1-dpcm-alloc-l1, "
        "ppo-l2-dpcm-alloc-l2 and ppo-l3-dpcm-alloc over their level's dpcm-alloc, bc-… the same runs' clones of "
        "their classical teacher before PPO, ppo-scratch-l1..3-dpcm the paper's recipe), or your own RatePolicy "
        f"class as {USER}")


def is_agent(policy: str) -> bool:
    return policy.startswith(AGENTS)


def kind(policy: str) -> str:
    """"built-in", "agent" or "user"; an unknown name is refused in one line with every known one."""
    if is_user_class(policy):
        return "user"
    if policy in POLICIES:
        return "built-in"
    if is_agent(policy):
        return "agent"
    raise ValueError(f"policy: unknown {policy!r} (expected one of {', '.join(POLICIES)}, a trained agent "
                     f"ppo-…/bc-… in --models, or {USER})")


def check_init(init: str) -> str:
    if init not in INITS:
        raise ValueError(f"init: expected one of {', '.join(INITS)}, got {init!r}")
    return init


def teacher(init: str) -> str | None:
    """The classical allocator an agent trained with `--init init` copies first and then sees (None: none)."""
    return None if check_init(init) == "none" else init


def agent_name(level: str, codecs: str, init: str) -> str:
    """ppo-l3 (over the level's own codecs), ppo-l3-dpcm (over dpcm); -scratch: the paper's init, no cloning."""
    name = ("ppo-scratch-" if init == "none" else "ppo-") + level.lower()
    return name if codecs == "level" else f"{name}-{codecs.replace(':', '_').replace('.', '_')}"


def level_scheme(level: str, codecs: str = "level") -> str:
    """The codec scheme an agent of `level` runs with: its level's Kalman-aided GRU-AE by default."""
    return f"kgru-{level.lower()}" if codecs == "level" else codecs
