"""`dpcm-alloc`: dpcm whose slot of N_z r bits is split over its best directions by their
weights, not r bits to each of the top N_z. Its allocation, its wire and its rate model."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from scc_net.rate import assemble
from scc_net.core import quantize
from scc_net.core import rng
from scc_net.core import scenario
from scc_net.core import sim
from scc_net.codecs.classical import make_codec
from scc_net.codecs.linear import DPCMAlloc
from scc_net.core.scenario import MAX_BITS

torch.set_num_threads(1)
GAIN = 1.0 - quantize.gauss_tables(MAX_BITS)[1]  # g(b) = 1 − δ_b: what a b-bit coefficient keeps


@settings(max_examples=60, deadline=None)
@given(lam=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=4), total=st.integers(0, 10))
def test_allocate_bits_is_the_best_split(lam, total):
    """The greedy split maximizes Σ λ_j g(b_j) over every split of min(total, J·cap) bits (brute force)."""
    got = quantize.allocate_bits(torch.tensor([lam], dtype=torch.float64), torch.tensor([total]), GAIN)[0]
    J, cap = len(lam), MAX_BITS
    assert int(got.sum()) == min(total, J * cap) and int(got.max()) <= cap
    score = lambda b: sum(l * float(GAIN[k]) for l, k in zip(lam, b))  # noqa: E731
    best = max(score(b) for b in itertools.product(range(cap + 1), repeat=J) if sum(b) == min(total, J * cap))
    assert score(got.tolist()) == pytest.approx(best, rel=1e-12, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(data=st.data(), J=st.integers(1, 6))
def test_bit_rows_round_trip_and_reject_damage(data, J):
    width = 6
    bits = data.draw(st.lists(st.integers(0, MAX_BITS), min_size=J, max_size=J).filter(lambda b: sum(b) <= width))
    idx = [data.draw(st.integers(0, (1 << b) - 1)) for b in bits]
    b_t, i_t = torch.tensor([bits]), torch.tensor([idx], dtype=torch.float64)
    row = quantize.to_bit_row(i_t, b_t, width, MAX_BITS)
    assert "".join(str(int(v)) for v in row[0]) == "".join(format(v, f"0{b}b") for v, b in zip(idx, bits) if b) \
        + "0" * (width - sum(bits))
    assert torch.equal(quantize.from_bit_row(row, b_t, MAX_BITS), i_t)
    n = sum(bits)
    (wire,) = quantize.pack_bit_rows(row.numpy(), np.array([n]))
    np.testing.assert_array_equal(quantize.unpack_bit_row(wire, n, width), row[0].numpy())
    with pytest.raises(ValueError):
        quantize.unpack_bit_row(wire + b"\x00", n, width)
    if n % 8:
        with pytest.raises(ValueError, match="padding"):
            quantize.unpack_bit_row(wire[:-1] + bytes([wire[-1] | 1]), n, width)


ALLOC = ["dpcm-alloc", "dpcm-alloc-l1", "dpcm-alloc-l2"]


@pytest.mark.parametrize("scheme", ALLOC)
@pytest.mark.parametrize("preset", ["paper-single", "paper-multi"])
def test_a_slot_spends_its_grant_and_the_rate_model_is_what_the_fusion_is_told(preset, scheme):
    """N_z r bits a slot, over at most min(n_y, 8, 6 N_z) directions (L1: min(n_y, 6 N_z)); and `rate_information` (what greedy scores)
    is exactly the information the decoder hands the fusion, Cᵀ Λ C, for every r."""
    scn = scenario.load(preset)
    codec = make_codec(scheme, scn, 0)
    B = 5
    g = torch.Generator().manual_seed(1)
    A = torch.randn(B, 8, 8, generator=g, dtype=torch.float64)
    P = A @ A.transpose(-1, -2) / 8 + 0.1 * torch.eye(8, dtype=torch.float64)
    w = torch.full((B, codec.n_y), 1.0, dtype=torch.float64)
    J = codec.rate_information(w, P)
    assert J.shape == (MAX_BITS + 1, B, 8, 8) and not J[0].any()
    for r in range(MAX_BITS + 1):
        rr = torch.full((B,), r)
        slot = codec.prepare(w, rr, (P[:, 0], P, P[:, 0]))
        assert slot.bits.shape == (B, codec.n_c) and (slot.bits.sum(-1) == codec.n_z * r).all()
        if r:
            torch.testing.assert_close(codec.C.T @ slot.model.prec @ codec.C, J[r], rtol=1e-9, atol=1e-12)


def _slot_errors(scn, scheme, P, r, n=4000, noise=1.0, codec=None):
    """One slot coded from the prior N(0, P) on n draws (the same draws for every scheme): the mean
    reconstruction error ‖y − ŷ‖², and the state error e = x − x̂ after the fusion's update with what the
    decoder hands it, ‖e‖² and eᵀ Θ̄ e (dpcm-alloc's control weight)."""
    codec = codec or make_codec(scheme, scn, 0)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 8, generator=g, dtype=torch.float64) @ torch.linalg.cholesky(P).T
    w = torch.full((n, codec.n_y), noise, dtype=torch.float64)
    y = x @ codec.C.T + noise**0.5 * torch.randn(n, codec.n_y, generator=g, dtype=torch.float64)
    zero, rr = torch.zeros(n, 8, dtype=torch.float64), torch.full((n,), r)
    state = (zero, P.expand(n, 8, 8), zero)
    q, _ = codec.encode(y, w, rr, state)
    codec.replica = None  # decode from the codeword alone
    d, _ = codec.decode(q, w, rr, state)
    P_post = torch.linalg.inv(torch.linalg.inv(P) + codec.C.T @ d.precision[0] @ codec.C)
    e = x - (d.y_hat @ d.precision[0] @ codec.C) @ P_post.T
    theta = make_codec("dpcm-alloc", scn, 0).weight
    return {"L1": ((y - d.y_hat) ** 2).sum(-1).mean(), "L2": (e * e).sum(-1).mean(),
            "L3": ((e @ theta) * e).sum(-1).mean()}


@pytest.mark.parametrize("preset,r", [("paper-single", 2), ("paper-single", 4), ("paper-multi", 4)])
def test_each_level_spends_its_bits_on_its_own_error(preset, r):
    """The paper's three levels as classical codes: on the same draws, dpcm-alloc-l1 reconstructs y best,
    dpcm-alloc-l2 estimates the state best, dpcm-alloc (L3) has the lowest control-weighted error; and each
    beats dpcm, which sends r bits on each of the top N_z control directions, on its own error."""
    scn = scenario.load(preset)
    g = torch.Generator().manual_seed(1)
    A = torch.randn(8, 8, generator=g, dtype=torch.float64)
    P = A @ A.T / 8 + 0.1 * torch.eye(8, dtype=torch.float64)
    errs = {s: _slot_errors(scn, s, P, r) for s in ["dpcm"] + ALLOC}
    for level, own in (("L1", "dpcm-alloc-l1"), ("L2", "dpcm-alloc-l2"), ("L3", "dpcm-alloc")):
        best = min(errs, key=lambda s: float(errs[s][level]))
        assert best == own, (level, {s: float(e[level]) for s, e in errs.items()})


class _EightDirections(DPCMAlloc):
    """dpcm-alloc-l1 as it was: at most 8 directions (the state's dimension) at every level."""

    @property
    def n_c(self) -> int:
        return min(self.n_y, 8, self.n_z * MAX_BITS)


@pytest.mark.parametrize("noise", [1.0, 30.0])
def test_l1_spends_bits_on_the_noise_of_y_too(noise):
    """L1 reconstructs y, noise and all: at 18 bits a slot dpcm-alloc-l1 may code up to 18 of y's 20 whitened
    directions, not only the state's 8, which lowers the one-slot rec error in both regimes (most in the
    bad one, where every direction is noisy); with reverse water-filling on Cov(y) = C P Cᵀ + W (`bound.water_filling`) below it."""
    from scc_net.core.bound import water_filling

    scn = scenario.load("paper-single")
    g = torch.Generator().manual_seed(1)
    A = torch.randn(8, 8, generator=g, dtype=torch.float64)
    P = A @ A.T / 8 + 0.1 * torch.eye(8, dtype=torch.float64)
    codec = make_codec("dpcm-alloc-l1", scn, 0)
    assert codec.n_c == 18 and make_codec("dpcm-alloc-l2", scn, 0).n_c == 8
    old = _EightDirections(scn.sensors[0].C, 3, scn.plant(), scn.sigma0, level="L1")
    new_err = float(_slot_errors(scn, None, P, 6, noise=noise, codec=codec)["L1"])
    old_err = float(_slot_errors(scn, None, P, 6, noise=noise, codec=old)["L1"])
    C = codec.C.numpy()
    limit = water_filling(np.linalg.eigvalsh(C @ P.numpy() @ C.T + noise * np.eye(20)), 18)
    assert limit < new_err < 0.8 * old_err, (limit, new_err, old_err)  # measured: 6.4 < 9.7 < 13.1, 173 < 259 < 386


def test_an_unknown_level_is_refused_by_name():
    with pytest.raises(ValueError, match="level: expected L1, L2 or L3, got 'L4'"):
        DPCMAlloc(np.eye(8), 1, scenario.load("paper-single").plant(), 1.0, level="L4")


def test_dpcm_alloc_runs_where_dpcm_runs():
    """It codes against the fusion's prior with the scenario's downlink, like dpcm, and keeps dpcm's wire size."""
    doc_scn = scenario.load("paper-multi")
    codec = make_codec("dpcm-alloc", doc_scn, 0)
    assert codec.downlink == "prior" and codec.silence().shape == (1, codec.n_z * MAX_BITS)
    system, pol = assemble.build(doc_scn, "dpcm-alloc", policy="greedy-l3", budget=4.0)
    ro = sim.rollout(system, pol, rng.draw_tapes(doc_scn, 2, 2, 20), 20)
    assert all(len(w) > 0 for w in ro.codewords)
    assert (ro.bits.sum(-1) * 20 <= 4.0 * 20 + 0.01 * 4.0 * doc_scn.slots + 1e-9).all()  # the guard's slack


def test_a_greedy_teacher_scores_bits_with_the_code_it_teaches_over():
    """A PPO agent over dpcm-alloc clones the greedy that `sim --policy greedy-l3` runs over dpcm-alloc (the code's
    own model), not greedy's dpcm model, which grants otherwise."""
    from scc_net.rate.envs import RateVectorEnv
    from scc_net.rate.policies import Greedy, BETA

    env = RateVectorEnv("paper-multi", "L3", num_envs=4, budget=4.0, codecs="dpcm-alloc", teacher="greedy", horizon=12)
    env.reset(seed=3)
    _, ref = assemble.build(env.scn, "dpcm-alloc", "greedy-l3", budget=4.0, horizon=12)
    dpcm_model = Greedy("L3", env.scn, 4.0, BETA["L3"], 12)
    differs = False
    for t in range(12):
        bad = torch.as_tensor(env.tapes.bad[:, t])
        obs = sim.observation(env.state, bad)
        assert torch.equal(env.proposal, ref.act(obs, None)[0])
        differs |= not torch.equal(env.proposal, dpcm_model.act(obs, None)[0])
        env.step(env.proposal.numpy())
    assert differs
