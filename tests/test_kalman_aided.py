"""Kalman-aided codecs (kgru/kae): an untrained one is its classical skip path bit for bit, its decoder
is a pure function of its inputs (the in-process replica changes nothing), the same bits at any batch
size, each level's closed-loop training step lowers its own loss, and checkpoints are refused by name."""
from __future__ import annotations

import json

import pytest
import torch

from scc_net.codecs import models, registry
from scc_net.codecs.classical import make_codec
from scc_net.codecs.kalman_aided import KalmanAided
from scc_net.codecs.learned import LearnedCodec
from scc_net.core.policy import Fixed
from scc_net.rate.policies import Equal
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import load
from scc_net.core.sim import System, observe, reset, rollout, sha256_codewords, slot_noise, step
from scc_net.core.seeds import GATE_SEED
from scc_net.rate.gate import GATE_SEMS
from scc_net.study.gate_codec import regate
from scc_net.study.losses import loop_loss, random_rates, training_scenario

torch.set_num_threads(1)


def _perturbed(codec: KalmanAided, seed: int = 0, std: float = 0.5) -> KalmanAided:
    """Non-zero heads, as after training, so that the network actually moves values (all weights from `seed`)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in codec.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64) * 0.3)
    with torch.no_grad():
        for net in (codec.enc_net, codec.dec_net):
            net.head.weight.copy_(torch.randn(net.head.weight.shape, generator=gen, dtype=torch.float64) * std)
    return codec


def _run(scn, codecs, pol, tapes, T):
    ro = rollout(System(scn, codecs, budget=6.0), pol, tapes, T)
    return sha256_codewords(ro.codewords), ro.cost


@pytest.mark.parametrize("preset,base,pol", [
    ("paper-single", "sdp-dpcm", Fixed(1, 1)),
    ("paper-single", "dpcm-alloc-l1", Fixed(2, 1)),  # the default skip paths at L1 and L2 (`models.skip_scheme`)
    ("paper-single", "sdp-dpcm-l2", Fixed(1, 1)),
    ("paper-single", "dpcm-alloc-l2", Fixed(1, 1)),  # the one before
    ("paper-multi", "dpcm", Equal(6.0, [1] * 4)),
    ("paper-multi", "dpcm-alloc", Equal(8.0, [1] * 4)),  # its coefficients are its directions, not N_z
])
@pytest.mark.parametrize("layout", [{"recurrent": True, "memory": "beside"}, {"recurrent": True, "memory": "path"},
                                    {"recurrent": False}], ids=["kgru-beside", "kgru-path", "kae"])
def test_untrained_codec_is_its_skip_path_bit_for_bit(preset, base, pol, layout):
    scn = load(preset)
    tapes = draw_tapes(scn, 11, 3, 60)
    classical = _run(scn, [make_codec(base, scn, s) for s in range(scn.S)], pol, tapes, 60)
    aided = _run(scn, [KalmanAided(make_codec(base, scn, s), **layout) for s in range(scn.S)], pol, tapes, 60)
    assert aided[0] == classical[0]
    assert torch.equal(aided[1], classical[1])
    # ... and a trained one is not: the test can fail.
    moved = _run(scn, [_perturbed(KalmanAided(make_codec(base, scn, s), **layout)) for s in range(scn.S)],
                 pol, tapes, 60)
    assert moved[0] != classical[0]


def test_a_gate_that_is_off_is_the_skip_path_at_that_rate():
    scn = load("paper-single")
    tapes = draw_tapes(scn, 12, 3, 40)
    codec = _perturbed(KalmanAided(make_codec("sdp-dpcm", scn, 0)))
    codec.active[2] = False
    classical = make_codec("sdp-dpcm", scn, 0)
    assert _run(scn, [codec], Fixed(2, 1), tapes, 40)[0] == _run(scn, [classical], Fixed(2, 1), tapes, 40)[0]
    assert _run(scn, [codec], Fixed(3, 1), tapes, 40)[0] != _run(scn, [classical], Fixed(3, 1), tapes, 40)[0]


def test_the_gate_takes_only_a_significant_paired_gain(monkeypatch):
    """A held-out gain that is noise (the corrected mean is lower, but by less than 2 standard errors of the
    paired difference) leaves the rate's corrections off, which the rule `corrected < skip path` would take;
    a clear gain switches them on. Per-episode losses are constructed: skip path ~ 100 ± 10, and per rate a
    paired difference of a chosen mean plus noise of standard deviation exactly 1 (SEM 1/6 on 36 episodes)."""
    from scc_net.study import gate_codec
    E = 36
    gen = torch.Generator().manual_seed(0)
    skip = 100 + 10 * torch.randn(E, generator=gen, dtype=torch.float64)
    noise = torch.randn(E, generator=gen, dtype=torch.float64)
    noise = (noise - noise.mean()) / noise.std()
    mean_gain = {1: 1.0, 2: 0.1, 3: -0.5, 4: 0.0, 5: 0.3, 6: 0.4}  # in SEMs: 6, 0.6, -3, 0, 1.8, 2.4
    want_on = {1: True, 2: False, 3: False, 4: False, 5: False, 6: True}

    def losses(level, codec, scn, seed, episodes, slots, r, first_episode=0, burn_in=0):
        rate = int(r[0])
        assert episodes == E and bool((r == rate).all()) and seed == GATE_SEED  # the gate's own episodes
        return skip - (mean_gain[rate] + noise) if codec.active[rate] else skip.clone()

    monkeypatch.setattr(gate_codec, "episode_losses", losses)
    scn = load("paper-single")
    codec = KalmanAided(make_codec("sdp-dpcm", scn, 0))
    gate = gate_codec.gate_rates(codec, "L3", scn, E)
    for r, g in gate.items():
        assert g["gain"] == pytest.approx(mean_gain[int(r)])
        assert g["gain_sem"] == pytest.approx(1 / 6)
        assert g["corrected"] < g["skip_path"] or mean_gain[int(r)] <= 0  # `corrected < skip path` would take 2, 5 and 6
        assert g["on"] == want_on[int(r)] == bool(codec.active[int(r)]), r


@pytest.mark.parametrize("base", ["sdp-dpcm", "sdp-dpcm-l2", "dpcm"])
def test_decoder_does_not_depend_on_the_replica(base):
    """In-process the decoder may reuse what the encoder's replica computed; from the bytes alone, as the
    emulator's fusion decodes, it must get exactly the same."""
    scn = load("paper-single")
    codec = _perturbed(KalmanAided(make_codec(base, scn, 0)))
    tapes = draw_tapes(scn, 2, 4, 30)
    sys_ = System(scn, [codec], budget=9.0)
    st = reset(sys_, torch.as_tensor(tapes.x0))
    fresh = st.dec[0]
    r = torch.full((4, 1), 3)
    with torch.no_grad():
        for t in range(30):
            noise = slot_noise(tapes, t)
            _, ws = observe(sys_, st.x, noise)
            st, out = step(sys_, st, r, noise)
            words = codec.pack(out.q[0].numpy(), r[:, 0].numpy())
            q = torch.stack([torch.as_tensor(codec.unpack(w, 3)) for w in words])
            codec.replica = None
            d, fresh = codec.decode(q, ws[0], r[:, 0], fresh)
            assert torch.equal(fresh[0][0], st.dec[0][0][0])  # the decoder's next prior, bit for bit
            assert torch.equal(fresh[1], st.dec[0][1])  # and its GRU memory
            assert torch.equal(d.y_hat, out.y_hat[0])


@pytest.mark.parametrize("codec_fn", [
    lambda scn: _perturbed(KalmanAided(make_codec("sdp-dpcm", scn, 0))),
    lambda scn: _perturbed(KalmanAided(make_codec("dpcm", scn, 0), recurrent=False)),
    lambda scn: _perturbed(KalmanAided(make_codec("sdp-dpcm-l2", scn, 0), recurrent=False)),
    lambda scn: LearnedCodec(20, 3, recurrent=True, y_scale=4.0),
], ids=["kgru-sdp", "kae-dpcm", "kae-sdp-l2", "gru"])
def test_same_bits_at_batch_1_and_64(codec_fn):
    scn = load("paper-single")
    torch.manual_seed(0)
    codec = codec_fn(scn)
    sys_ = System(scn, [codec], budget=6.0)
    T = 40
    together = rollout(sys_, Fixed(2, 1), draw_tapes(scn, 1, 64, T), T).codewords
    alone = [rollout(sys_, Fixed(2, 1), draw_tapes(scn, 1, 1, T, first_episode=e), T).codewords[0] for e in range(64)]
    assert together == alone


@pytest.mark.parametrize("level", ["L1", "L2", "L3"])
@pytest.mark.parametrize("arch", ["kgru", "kae"])
def test_closed_loop_training_step_lowers_its_own_loss(level, arch):
    """From corrections that spoil the skip path, a few closed-loop steps on the level's own loss recover:
    the gradient through decoder, straight-through quantizer, Kalman filter and plant points the right way.
    (From the skip path itself, gains are small and noisy: README, Kalman-aided codecs.)"""
    scn = training_scenario(load("paper-single"), 0)
    # Spoiled by heads of std 0.2: at 0.5 the many 1-2-bit coefficients of the dpcm-alloc skip paths (L1, L2)
    # flip so often that 8 steps of a rough, straight-through landscape prove little either way.
    codec = _perturbed(KalmanAided(make_codec(models.skip_scheme(scn, level), scn, 0), recurrent=registry.ARCHS[arch]),
                       std=0.2)
    r = random_rates(16, torch.Generator().manual_seed(0))
    loss = lambda: loop_loss(level, codec, scn, 5, 16, 30, r, burn_in=10)  # noqa: E731
    with torch.no_grad():
        first = float(loss())
    opt = torch.optim.Adam(codec.parameters(), lr=3e-3)
    for _ in range(8):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    assert codec.enc_net.head.weight.grad.abs().sum() > 0  # the gradient reaches the encoder too
    with torch.no_grad():
        assert float(loss()) < first


def test_training_ships_its_best_heldout_weights(tmp_path):
    """Step 0 (the skip path) is a candidate: training never ships weights that are worse on the held-out loss."""
    from pathlib import Path

    from scc_net.study.train import TrainConfig, train_codec
    text = (Path(__file__).parents[1] / "scc_net/core/presets/paper-single.toml").read_text()
    short = tmp_path / "short.toml"
    short.write_text(text.replace("slots = 500", "slots = 60").replace('name = "paper-single"', 'name = "short"'))
    cfg = TrainConfig(scenario=str(short), sensor=0, arch="kgru", level="L3", steps=4, batch=16, slots=30,
                      lr=3e-2, eval_every=2, heldout=12, gate_episodes=12, burn_in=10)  # far too large a step
    card = train_codec(cfg, tmp_path / "m", progress=False)
    curve = [float(line.split(",")[2]) for line in
             (tmp_path / "m/short/kgru-l3/s0.curve.csv").read_text().splitlines()[1:]]
    assert card["final_heldout_loss"] == min(curve)
    for g in card["gate"].values():  # corrections stay on only where they beat the skip path significantly
        assert g["gain"] == pytest.approx(g["skip_path"] - g["corrected"])
        assert g["on"] == (g["gain"] > 0 and g["gain"] > GATE_SEMS * g["gain_sem"])
    # The gate's episodes are its own, not the ones that picked the weights; regating (no retraining) with the
    # same rule on them reproduces training's gate and says so.
    assert card["gate_eval"] == {"episodes": 12, "seed": GATE_SEED} and card["heldout_eval"]["seed"] != GATE_SEED
    before = dict(card["gate"])
    back = regate(tmp_path / "m/short/kgru-l3/s0.pt", ["train", "regate", "s0.pt"])
    assert back["gate"] == before and back["regated"]["gate_before"] == before
    assert back["regated"]["command"] == "scc-net train regate s0.pt"
    saved, _ = models.load(tmp_path / "m/short/kgru-l3/s0.pt", load(str(short)), 0)
    assert [bool(saved.active[int(r)]) for r in before] == [g["on"] for g in before.values()]
    if card["shipped_step"] == 0:  # then the shipped codec is the skip path, bit for bit
        scn = load(str(short))
        codec, _ = models.load(tmp_path / "m/short/kgru-l3/s0.pt", scn, 0)
        tapes = draw_tapes(scn, 3, 2, 40)
        assert _run(scn, [codec], Fixed(2, 1), tapes, 40)[0] == \
            _run(scn, [make_codec("sdp-dpcm", scn, 0)], Fixed(2, 1), tapes, 40)[0]


def test_a_kgru_started_from_a_kae_is_that_kae_bit_for_bit(tmp_path):
    """`train codec --arch kgru --init <a kae>`: kae's body and heads with a memory term at zero, the same codewords
    and costs; a memory that is not zero moves them (the test can fail). Then trained zero steps, the kgru ships
    what the kae ships, gate and all."""
    from pathlib import Path

    from scc_net.study.train import TrainConfig, train_codec
    scn = load("paper-single")
    kae = _perturbed(KalmanAided(make_codec("sdp-dpcm-l2", scn, 0), recurrent=False), std=0.2)
    kgru = models.kgru_from_kae(kae, models.meta_for(scn, 0, "kae", "small", "L2", 1.0), scn, 0)
    assert kgru.recurrent and kgru.dec_net.mem is not None and not kgru.dec_net.mem.weight.any()
    tapes = draw_tapes(scn, 11, 3, 60)
    ref = _run(scn, [kae], Fixed(1, 1), tapes, 60)
    got = _run(scn, [kgru], Fixed(1, 1), tapes, 60)
    assert got[0] == ref[0] and torch.equal(got[1], ref[1])
    with torch.no_grad():
        kgru.dec_net.mem.weight.copy_(torch.randn(kgru.dec_net.mem.weight.shape, generator=torch.Generator().manual_seed(2),
                                                  dtype=torch.float64))
    assert _run(scn, [kgru], Fixed(1, 1), tapes, 60)[0] != ref[0]

    text = (Path(__file__).parents[1] / "scc_net/core/presets/paper-single.toml").read_text()
    short = tmp_path / "short.toml"
    short.write_text(text.replace("slots = 500", "slots = 40").replace('name = "paper-single"', 'name = "short"'))
    common = dict(scenario=str(short), sensor=0, level="L2", batch=8, slots=20, eval_every=1, heldout=6,
                  gate_episodes=6, burn_in=5)
    train_codec(TrainConfig(arch="kae", steps=2, lr=3e-2, **common), tmp_path / "m", progress=False)
    kae_pt = tmp_path / "m/short/kae-l2/s0.pt"
    card = train_codec(TrainConfig(arch="kgru", steps=0, init="kae", **common), tmp_path / "m", progress=False)
    assert card["init_from"] == str(kae_pt) and card["gate"] == json.loads(kae_pt.with_suffix(".json").read_text())["gate"]
    small = load(str(short))
    a, _ = models.load(kae_pt, small, 0)
    b, meta = models.load(tmp_path / "m/short/kgru-l2/s0.pt", small, 0)
    assert meta["memory"] == "beside" and meta["base"] == "sdp-dpcm-l2"
    tapes = draw_tapes(small, 3, 3, 40)
    assert _run(small, [b], Fixed(1, 1), tapes, 40)[0] == _run(small, [a], Fixed(1, 1), tapes, 40)[0]
    with pytest.raises(ValueError, match="gives a kgru with its memory beside, not --memory path"):
        train_codec(TrainConfig(arch="kgru", steps=0, init="kae", memory="path", **common), tmp_path / "m",
                    progress=False)
    with pytest.raises(ValueError, match="--init kae: for --arch kgru"):
        train_codec(TrainConfig(arch="kae", steps=0, init="kae", **common), tmp_path / "m", progress=False)
    with pytest.raises(ValueError, match="a kae/small codec, expected kae/paper"):
        train_codec(TrainConfig(arch="kae", steps=0, size="paper", init=str(kae_pt), **common), tmp_path / "n",
                    progress=False)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    single, multi = load("paper-single"), load("paper-multi")
    codec = _perturbed(KalmanAided(make_codec("sdp-dpcm", single, 0)))
    meta = models.meta_for(single, 0, "kgru", "small", "L3", 1.0)
    assert meta["base"] == "sdp-dpcm"
    models.save(tmp_path / "k.pt", codec, meta)
    back, _ = models.load(tmp_path / "k.pt", single, 0)
    tapes = draw_tapes(single, 4, 3, 20)
    assert _run(single, [back], Fixed(2, 1), tapes, 20)[0] == _run(single, [codec], Fixed(2, 1), tapes, 20)[0]
    with pytest.raises(ValueError, match="n_z = 3.*n_z = 1"):
        models.load(tmp_path / "k.pt", multi, 0)
    m0 = KalmanAided(make_codec("dpcm", multi, 0))
    models.save(tmp_path / "m0.pt", m0, models.meta_for(multi, 0, "kgru", "small", "L3", 1.0))
    with pytest.raises(ValueError, match="C_sha256"):
        models.load(tmp_path / "m0.pt", multi, 1)
    with pytest.raises(ValueError, match="--base"):
        models.meta_for(single, 0, "kgru", "small", "L3", 1.0, base="pca")


def test_greedy_scores_a_kalman_aided_codec_by_its_skip_paths_rate_model():
    """The decoder reports its skip path's covariances whatever the weights, so the information greedy scores bits
    with (`Codec.rate_information`) is the skip path's: dpcm-alloc-l2's here, not dpcm's model."""
    scn = load("paper-single")
    base = make_codec("dpcm-alloc-l2", scn, 0)
    codec = _perturbed(KalmanAided(make_codec("dpcm-alloc-l2", scn, 0)))
    g = torch.Generator().manual_seed(2)
    A = torch.randn(3, 8, 8, generator=g, dtype=torch.float64)
    P = A @ A.transpose(-1, -2) / 8 + 0.1 * torch.eye(8, dtype=torch.float64)
    w = torch.ones(3, base.n_y, dtype=torch.float64)
    assert torch.equal(codec.rate_information(w, P), base.rate_information(w, P))


@pytest.mark.parametrize("gain_at_1, want_on", [(0.0, True), (-0.5, False)])
def test_the_gate_at_one_bit_weighs_the_time_shared_rates_too(monkeypatch, gain_at_1, want_on):
    """A codec trained at 0.5 bit per element (one bit every other slot) uses r = 1's corrections there too, so
    r = 1's gate pools both schedules; a gain at 0.5 switches it on where r = 1 alone shows none, but not where
    r = 1 alone loses significantly (−0.5 = 3 SEM): one rate's gain does not buy another's loss."""
    from scc_net.study import gate_codec
    E = 36
    gen = torch.Generator().manual_seed(0)
    skip = 100 + 10 * torch.randn(E, generator=gen, dtype=torch.float64)
    noise = torch.randn(E, generator=gen, dtype=torch.float64)
    noise = (noise - noise.mean()) / noise.std()
    mean_gain = {0.5: 2.0, 1.0: gain_at_1, 2.0: 1.0, 3.0: 0.0, 4.0: 0.0, 5.0: 0.0, 6.0: 0.0}
    seen = []

    def losses(level, codec, scn, seed, episodes, slots, r, first_episode=0, burn_in=0):
        e = float(r[0])
        seen.append(e)
        return skip - (mean_gain[e] + noise) if codec.active[max(1, int(e))] else skip.clone()

    monkeypatch.setattr(gate_codec, "episode_losses", losses)
    scn = load("paper-single")
    codec = KalmanAided(make_codec("sdp-dpcm", scn, 0))
    gate = gate_codec.gate_rates(codec, "L3", scn, E, fractions=(0.5,))
    assert seen.count(0.5) == 2 and seen.count(1.0) == 2  # both schedules, corrections off and on
    assert gate["1"]["on"] == want_on == bool(codec.active[1])
    assert gate["1"]["gain"] == pytest.approx((2.0 + gain_at_1) / 2)
    assert set(gate["1"]["by_rate"]) == {"0.5", "1"}
    assert gate["1"]["by_rate"]["0.5"]["gain"] == pytest.approx(2.0)
    assert gate["2"]["on"] and "by_rate" not in gate["2"]  # the other rates alone, as without fractions
