"""Where a cloned rate agent is deployed: per budget, over its teacher, by the paired rule of `gate`.

Training gates the weights it ships (`ppo.train_rate`); `scc-net train regate` gates a trained agent
again without retraining.
"""
from __future__ import annotations

import json
from pathlib import Path

from scc_net.core.levels import episode_loss
from scc_net.core.scenario import Scenario
from scc_net.core.scenario import load as load_scenario
from scc_net.core.seeds import GATE_SEED
from scc_net.core.sim import evaluate
from scc_net.core.training import provenance, write_card
from scc_net.rate.agent import FORMAT, Agent, PPOPolicy, at_budgets, load_agent, per_budget, save_agent
from scc_net.rate.gate import GATE_SEMS, paired_gate
from scc_net.rate.policies import make_teacher
from scc_net.codecs.models import read

GATE_EPISODES = 64  # per budget


def gate_budgets(agent: Agent, meta: dict, scn: Scenario, budgets: tuple[float, ...], episodes: int,
                 seed: int = GATE_SEED, horizon: int | None = None) -> dict[str, dict]:
    """Where a cloned agent is deployed (`PPOPolicy.gate`): at each budget, `episodes` episodes of `seed` run
    once with the teacher and once with the agent on the same noise; the agent is on at that budget only
    for a paired gain in its level's loss above 2 SEM (`gate.paired_gate`, the codecs' rule), else the
    teacher runs there bit for bit. The seed is not the selection's, so the checkpoint chosen on those
    episodes is not also judged on them. Returns, per budget, both mean losses, the gain, its SEM, the decision."""
    if meta.get("teacher") is None:
        raise ValueError("gate: the agent has no teacher (trained with --init none); there is nothing to gate to")
    T, level = horizon or scn.slots, meta["level"]
    sys_, R = at_budgets(scn, level, meta["codecs"], budgets, episodes)
    teacher = make_teacher(meta["teacher"], level, scn, R, T, sys_.codecs)
    agent_pol = PPOPolicy(agent, level, R, T, scn, meta["teacher"], sys_.codecs)
    loss = {who: per_budget(episode_loss(level, evaluate(sys_, pol, len(R), seed, T)), budgets, episodes)
            for who, pol in (("teacher", teacher), ("agent", agent_pol))}
    return {f"{b:g}": {"teacher": float(t.mean()), "agent": float(a.mean()), **paired_gate(t, a)}
            for (b, t), (_, a) in zip(loss["teacher"], loss["agent"])}


def gate_card(gate: dict[str, dict], episodes: int, seed: int) -> dict:
    return {"budgets": gate, "episodes_per_budget": episodes, "seed": seed,
            "rule": f"the agent's grants at a budget iff its paired gain over the teacher > 0 and > {GATE_SEMS:g} SEM; "
                    "the teacher's at every other budget (gate_agent.gate_budgets)"}


def regate(path: Path, argv: list[str] | None = None, episodes: int = GATE_EPISODES,
           scn: Scenario | None = None) -> dict:
    """Gate a trained cloned agent (agent.pt) without retraining: the weights stay, its meta and card get the
    gate of `gate_budgets` over the card's training budgets; the card's earlier gate is kept under `regated`.
    `scn` overrides the preset the agent names (an agent of a scenario file)."""
    path = Path(path)
    blob, meta = read(path, FORMAT, "rate agent", "scc-net train rate")
    card_path = path.with_suffix(".json")
    if not card_path.is_file():
        raise ValueError(f"{path}: no card {card_path.name} beside it (regate needs its training budgets)")
    card = json.loads(card_path.read_text())
    budgets = tuple(float(b) for b in card["config"]["budgets"])
    scn = scn or load_scenario(meta["scenario"])
    agent, _ = load_agent(path, scn)
    gate = gate_budgets(agent, meta, scn, budgets, episodes)
    save_agent(path, {**meta, "gate": gate}, blob["state_dict"])
    card["regated"] = {**provenance(argv or ["train", "regate", str(path)]), "gate_before": card["gate"]}
    card["gate"] = gate_card(gate, episodes, GATE_SEED)
    write_card(path, card)
    return card
