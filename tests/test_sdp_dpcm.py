"""sdp-dpcm and sdp-dpcm-l2: exact bit budget, codeword round trips, the fusion reproduces the decoder's
estimate, batch invariance; sdp-dpcm at 6 bits per slot comes within 1 % of uncompressed control on
paper-single, sdp-dpcm-l2 codes directions over the whole state."""
from __future__ import annotations


import numpy as np
import pytest
import torch

from scc_net.codecs.linear import Slot
from scc_net.codecs.classical import make_codec
from scc_net.core.policy import Fixed
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import MAX_BITS, load
from scc_net.rate.assemble import build
from scc_net.core.sim import System, reset, rollout, slot_noise, step

torch.set_num_threads(1)


@pytest.fixture(scope="module", params=["sdp-dpcm", "sdp-dpcm-l2"])
def single(request):
    scn = load("paper-single")
    return scn, make_codec(request.param, scn, 0)


def test_bits_split_across_directions_sum_to_the_budget(single):
    _, codec = single
    for regime in (0, 1):
        for r in range(MAX_BITS + 1):
            assert int(codec.dir_bits[regime, r].sum()) == codec.n_z * r


@pytest.mark.parametrize("r", range(1, MAX_BITS + 1))
def test_codeword_round_trip(single, r):
    _, codec = single
    gen = torch.Generator().manual_seed(r)
    bits = codec.dir_bits[torch.randint(0, 2, (16,), generator=gen), r]
    idx = torch.floor(torch.rand(16, codec.n_c, generator=gen) * torch.pow(2.0, bits.double())) * (bits > 0)
    slot = Slot(bits, None)
    row = codec.to_wire(idx, slot)
    words = codec.pack(row.numpy(), np.full(16, r))
    assert all(len(w) == (codec.n_z * r + 7) // 8 for w in words)
    back = torch.stack([torch.as_tensor(codec.unpack(w, r)) for w in words])
    assert torch.equal(codec.from_wire(back, slot), idx)
    with pytest.raises(ValueError):
        codec.unpack(words[0] + b"\0", r)


def test_fusion_estimate_is_the_decoders_copy(single):
    """One sensor: the fusion's estimate is the decoder's x̌, bit for bit (so the plant gets the control both
    ends of the code predict with)."""
    scn, codec = single
    sys_ = System(scn, [codec], budget=6.0)
    tapes = draw_tapes(scn, 3, 2, 30)
    st = reset(sys_, torch.as_tensor(tapes.x0))
    r = torch.full((2, 1), 2)
    for t in range(30):
        st, out = step(sys_, st, r, slot_noise(tapes, t))
        x_pred_dec = st.dec[0][0]  # the decoder's next prior: F x̌ + G u + H x_des
        fusion_pred = (sys_.m["F"] @ out.x_hat.unsqueeze(-1)).squeeze(-1) + (sys_.m["G"] @ out.u.unsqueeze(-1)).squeeze(
            -1) + (sys_.m["H"] @ out.x_des.unsqueeze(-1)).squeeze(-1)
        assert torch.equal(x_pred_dec, fusion_pred)


def test_one_sensor_on_the_whole_cart_pole_holds_it_at_4_bits():
    """With the fusion's own rounding of x̌, the two drifted apart on the unstable plant (1e-16 at slot 5, 0.4
    at slot 350) and every one of these episodes was lost; uc's cost is 0.097."""
    scn = load("cartpole-one-sensor")
    sys_ = System(scn, [make_codec("sdp-dpcm", scn, 0)], budget=4.0)
    ro = rollout(sys_, Fixed(4, 1), draw_tapes(scn, 0, 8, scn.slots), scn.slots, hash_codewords=False)
    assert float(ro.cost.max()) < 0.2, ro.cost


def test_within_one_percent_of_uncompressed_at_6_bits():
    scn = load("paper-single")
    tapes = draw_tapes(scn, 0, 6, scn.slots)
    cost = {}
    for scheme in ("uc", "sdp-dpcm"):
        sys_, pol = build(scn, scheme, rate=2)
        cost[scheme] = rollout(sys_, pol, tapes, scn.slots, hash_codewords=False).cost
    excess = float((cost["sdp-dpcm"] - cost["uc"]).mean())
    assert excess < 0.01 * float(cost["uc"].mean()), (excess, float(cost["uc"].mean()))


def test_same_codewords_at_any_batch_size(single):
    scn, codec = single
    sys_ = System(scn, [codec], budget=9.0)
    tapes = draw_tapes(scn, 1, 3, 15)
    together = rollout(sys_, Fixed(3, 1), tapes, 15).codewords
    alone = [rollout(sys_, Fixed(3, 1), draw_tapes(scn, 1, 1, 15, first_episode=e), 15).codewords[0] for e in range(3)]
    assert together == alone


def test_l2_codes_the_whole_state_and_l3_the_controlled_vehicle():
    """est_mse counts both vehicles: sdp-dpcm-l2's directions reach all 8 states (8 of them, where N_z r bits
    allow), sdp-dpcm's N_z = 3 only the controlled vehicle's block."""
    scn = load("paper-single")
    l2, l3 = make_codec("sdp-dpcm-l2", scn, 0), make_codec("sdp-dpcm", scn, 0)
    assert (l2.n_c, l3.n_c) == (8, 3)
    assert l2.H[..., 4:].abs().amax() > 0.1 and l2.H[..., :4].abs().amax() > 0.1
    assert l3.H[..., 4:].abs().amax() == 0
    assert int((l2.dir_bits[0, 6] > 0).sum()) == 8  # 18 bits reach every direction
