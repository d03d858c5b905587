"""The shipped checkpoints are what `scc_net/study/shipped.py` says trained them: every command there has a card in
models/ that records exactly that command, and every agent `reproduce rate` evaluates is on disk."""
from __future__ import annotations

import json

import pytest

from scc_net.core.levels import LEVELS
from scc_net.study import reproduce_rate
from scc_net.study import shipped
from scc_net.codecs.models import DEFAULT_MODELS
from scc_net.rate.registry import agent_name


def _recorded(card, cmd: list[str]) -> bool:
    return json.loads(card.read_text())["command"].startswith("scc-net " + " ".join(cmd) + " ")


@pytest.mark.parametrize("cmd", [c for ch in shipped.chains("all") for c in ch], ids=lambda c: " ".join(c[3:10:2]))
def test_every_codec_command_has_its_card(cmd):
    scn, k, arch, level = cmd[3:10:2]
    card = DEFAULT_MODELS / scn / f"{arch}-{level.lower()}" / f"s{k}.json"
    assert card.is_file() and _recorded(card, cmd), card


@pytest.mark.parametrize("cmd", shipped.rate_commands(scratch=True), ids=lambda c: " ".join(c[5:8] + c[9:10]))
def test_every_rate_command_has_its_agent(cmd):
    name = agent_name(cmd[5], cmd[cmd.index("--codecs") + 1], cmd[cmd.index("--init") + 1])
    card = DEFAULT_MODELS / "paper-multi" / name / "agent.json"
    assert card.is_file(), card
    if "init" not in json.loads(card.read_text())["config"]:
        # The paper's-recipe agents' cards record no --init: theirs is --init none, the same command.
        i = cmd.index("--init")
        assert cmd[i + 1] == "none"
        cmd = cmd[:i] + cmd[i + 2:]
    assert _recorded(card, cmd), card


@pytest.mark.parametrize("level", LEVELS)
def test_every_agent_reproduce_rate_evaluates_is_shipped(level):
    for policy, _ in reproduce_rate.agents(level):
        kind, _, rest = policy.partition("-")
        weights = "clone.pt" if kind == "bc" else "agent.pt"
        assert (DEFAULT_MODELS / "paper-multi" / ("ppo-" + rest) / weights).is_file(), policy


def test_the_shipped_cart_pole_kgru_is_its_skip_path_where_its_gate_is_off():
    """kgru-l3 on the one-sensor cart-pole found no gain beyond two standard errors at any rate (its card's gate):
    shipped, it codes as sdp-dpcm does, bit for bit, and a user's plant gets what its skip path gives."""
    from scc_net.core.rng import draw_tapes
    from scc_net.core.scenario import load
    from scc_net.core.sim import metrics, rollout
    from scc_net.rate.assemble import build

    card = json.loads((DEFAULT_MODELS / "cartpole-one-sensor" / "kgru-l3" / "s0.json").read_text())
    assert card["base"] == "sdp-dpcm" and not any(g["on"] for g in card["gate"].values())
    scn = load("cartpole-one-sensor")
    tapes = draw_tapes(scn, 3, 2, 60)
    sha = [metrics(rollout(*build(scn, scheme, rate=4), tapes, 60), 3, 60)["codewords_sha256"]
           for scheme in ("kgru-l3", "sdp-dpcm")]
    assert sha[0] == sha[1]
