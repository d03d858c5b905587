"""Each level's training step reduces its own loss on a tiny codec, in seconds."""
from __future__ import annotations

import pytest
import torch

from scc_net.learned import LearnedCodec
from scc_net.scenario import load
from scc_net.policies import Fixed
from scc_net.rng import draw_tapes
from scc_net.sim import System, rollout
from scc_net.train import collect, l1_loss, l2_loss, loop_loss, random_rates, single_sensor, y_scale

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup():
    scn = single_sensor(load("paper-multi"), 0)
    data = collect(scn, seed=3, episodes=8, slots=20)
    return scn, data


@pytest.mark.parametrize("level", ["L1", "L2", "L3"])
@pytest.mark.parametrize("recurrent", [True, False])
def test_training_step_reduces_its_loss(setup, level, recurrent):
    scn, data = setup
    torch.manual_seed(0)
    codec = LearnedCodec(20, 1, size="small", recurrent=recurrent, y_scale=y_scale(data))
    gen = torch.Generator().manual_seed(0)
    r = random_rates(8, gen)
    loss = {
        "L1": lambda: l1_loss(codec, data, r),
        "L2": lambda: l2_loss(codec, scn, data, r),
        "L3": lambda: loop_loss("L3", codec, scn, 5, 8, 15, r),
    }[level]
    opt = torch.optim.Adam(codec.parameters(), lr=3e-3)
    first = float(loss().detach())
    for _ in range(15):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    assert float(loss().detach()) < first
    # The straight-through quantizer lets the loss reach the encoder, not just the decoder.
    assert codec.enc_out.weight.grad.abs().sum() > 0


def test_learned_codec_runs_in_the_simulator_and_packs(setup):
    scn, _ = setup
    codec = LearnedCodec(20, 1, size="small")
    sys_ = System(scn, [codec], budget=3.0)
    ro = rollout(sys_, Fixed(3, 1), draw_tapes(scn, 0, 2, 10), 10)
    assert len(ro.codewords[0]) == 10  # one byte (3 bits, padded) per slot
    with pytest.raises(ValueError):
        LearnedCodec(20, 1, size="huge")
