"""Each level's training step reduces its own loss on a tiny codec, in seconds."""
from __future__ import annotations

import pytest
import torch

from scc_net.codecs.learned import LearnedCodec
from scc_net.core.scenario import load
from scc_net.core.policy import Fixed
from scc_net.core.rng import draw_tapes
from scc_net.core.sim import System, rollout
from scc_net.study.losses import collect, l1_loss, l2_loss, loop_loss, random_rates, single_sensor, y_scale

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


def test_groups_share_their_channel_and_rate_and_nothing_else():
    """`--share G`: groups of G episodes take their first episode's noise states, link losses and r, and keep
    their own plant and sensor noise; every row's loss is the one it has alone on those tapes (sharing the
    covariance work changes no bit); offline training refuses it by name."""
    import dataclasses

    from scc_net.codecs import models
    from scc_net.study.losses import episode_losses, group_rates, shared_channels, training_scenario
    from scc_net.study.train import TrainConfig

    full = load("paper-single")
    scn = training_scenario(full, 0)
    tapes = draw_tapes(scn, 5, 6, 30)
    sh = shared_channels(tapes, 3)
    assert shared_channels(tapes, 1) is tapes
    for g in (0, 3):
        assert (sh.bad[g:g + 3] == tapes.bad[g]).all() and (sh.lost[g:g + 3] == tapes.lost[g]).all()
    assert not (tapes.bad[1] == tapes.bad[0]).all()  # Markov noise: the episodes did differ
    assert (sh.v == tapes.v).all() and all((a == b).all() for a, b in zip(sh.n, tapes.n))
    r = group_rates(7, 3, torch.Generator().manual_seed(0))
    assert len(r) == 7 and (r[:3] == r[0]).all() and (r[3:6] == r[3]).all()
    codec = models.build_codec(models.meta_for(full, 0, "kgru", "small", "L3", 1.0), scn, 0)
    rates = torch.tensor([2, 2, 2, 1, 1, 1])
    with torch.no_grad():
        together = episode_losses("L3", codec, scn, 5, 6, 20, rates, share=3)
        import scc_net.study.losses as losses_mod
        real = losses_mod.draw_tapes
        try:
            for e in range(6):
                one = dataclasses.replace(sh, x0=sh.x0[e:e + 1], v=sh.v[e:e + 1], n=[x[e:e + 1] for x in sh.n],
                                          bad=sh.bad[e:e + 1, :20], lost=sh.lost[e:e + 1, :20])
                losses_mod.draw_tapes = lambda *a, **k: one
                alone = episode_losses("L3", codec, scn, 5, 1, 20, rates[e:e + 1])
                assert torch.equal(alone, together[e:e + 1])
        finally:
            losses_mod.draw_tapes = real
    with pytest.raises(ValueError, match="--share"):
        TrainConfig(scenario="paper-single", sensor=0, arch="gru", level="L1", share=2)


def test_a_fraction_of_a_bit_is_time_shared_and_whole_bits_are_sent_every_slot():
    """Training at e = 0.5 bit per element sends one bit every other slot (the share `equal` gives each of
    paper-multi's sensors at R = 2); whole rates stay what they were, r every slot."""
    from scc_net.study.losses import PerEpisodeRate
    pol = PerEpisodeRate(torch.tensor([0.5, 0.25, 2.0, 1.0], dtype=torch.float64))
    acc, sent = pol.init_state(4), []
    for _ in range(8):
        r, acc = pol.act(None, acc)
        sent.append(r[:, 0])
    sent = torch.stack(sent, 1)
    assert sent[0].tolist() == [0, 1] * 4 and sent[1].tolist() == [0, 0, 0, 1] * 2
    assert sent[2].tolist() == [2] * 8 and sent[3].tolist() == [1] * 8


def test_l1_scores_only_the_slots_that_were_decoded(setup):
    """A silent slot has no ŷ: the L1 training loss takes nothing from it (the reported rec_mse counts it as
    ŷ = 0, so a loss that did would reward a codec for shrinking y by control rather than for coding it)."""
    from scc_net.codecs.classical import make_codec
    from scc_net.study.losses import episode_losses
    scn, _ = setup
    codec = make_codec("dpcm", scn, 0)
    e = torch.full((4,), 0.5, dtype=torch.float64)  # silent at slot 0, one bit at slot 1
    assert episode_losses("L1", codec, scn, 3, 4, 1, e).abs().max() == 0
    assert (episode_losses("L1", codec, scn, 3, 4, 2, e) > 0).all()


@pytest.mark.parametrize("rates, msg", [((1.5,), "--rates"), ((0,), "--rates"), ((7,), "--rates")])
def test_bad_training_rates_are_refused_by_name(rates, msg):
    from scc_net.study.train import TrainConfig
    with pytest.raises(ValueError, match=msg):
        TrainConfig(scenario="paper-multi", sensor=0, arch="kgru", level="L1", rates=rates)


def test_a_fraction_of_a_bit_needs_closed_loop_training():
    from scc_net.study.train import TrainConfig
    with pytest.raises(ValueError, match="closed-loop"):
        TrainConfig(scenario="paper-multi", sensor=0, arch="gru", level="L1", rates=(0.5, 1))
    assert TrainConfig(scenario="paper-multi", sensor=0, arch="kgru", level="L1", rates=(0.5, 1.0)).rates == (0.5, 1)


def test_whole_training_rates_stay_integers():
    """Offline training (gru/ae) indexes quantizer tables with r: `--rates 1,2` must draw integers as it did."""
    gen = torch.Generator().manual_seed(0)
    assert random_rates(8, gen, (1, 2)).dtype == torch.int64
    assert random_rates(8, gen, (0.5, 1)).dtype == torch.float64
