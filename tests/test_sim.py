"""The batched closed loop: determinism, batching, gradients, budgets, metrics, theory."""
from __future__ import annotations

import math
import tomllib

import control
import numpy as np
import pytest
import torch

from scc_net.rate import assemble
from scc_net.core import kalman
from scc_net.core.codec import Codec
from scc_net.core.policy import Fixed, PolicyObs
from scc_net.rate import policies
from scc_net.core import quantize
from scc_net.core import rng
from scc_net.core import scenario
from scc_net.core import sim

T64 = torch.float64
# Tiny batched 8x8 algebra: one intra-op thread is much faster on a small, shared machine.
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def single():
    return scenario.load("paper-single")


@pytest.fixture(scope="module")
def multi():
    return scenario.load("paper-multi")


def _kw(scn):
    return {"budget": 4.0} if scn.name == "paper-multi" else {"rate": 2}


def _run(scn, scheme, seed, episodes, slots, first_episode=0, **kw):
    system, pol = assemble.build(scn, scheme, **(kw or _kw(scn)))
    tapes = rng.draw_tapes(scn, seed, episodes, slots, first_episode=first_episode)
    return sim.rollout(system, pol, tapes, slots), system


# ---------------------------------------------------------------- determinism


@pytest.mark.parametrize("preset", ["paper-single", "paper-multi"])
def test_same_seed_same_codewords(preset):
    scn = scenario.load(preset)
    a, _ = _run(scn, "dpcm", 7, 2, 40)
    b, _ = _run(scn, "dpcm", 7, 2, 40)
    c, _ = _run(scn, "dpcm", 8, 2, 40)
    ma, mb, mc = (sim.metrics(ro, s, 40) for ro, s in ((a, 7), (b, 7), (c, 8)))
    assert ma["codewords_sha256"] == mb["codewords_sha256"]
    assert ma["lqr_cost"] == mb["lqr_cost"]
    assert ma["codewords_sha256"] != mc["codewords_sha256"]
    # Codeword length: N_z r bits per sensor and slot, whole bytes.
    per_slot = sum(quantize.n_bytes(s.n_z * 1) for s in scn.sensors) if preset == "paper-multi" else quantize.n_bytes(3 * 2)
    assert all(len(w) == 40 * per_slot for w in a.codewords)


def test_tapes_of_an_episode_do_not_depend_on_the_batch(single):
    batch = rng.draw_tapes(single, 3, 3, 25)
    for e in range(3):
        one = rng.draw_tapes(single, 3, 1, 25, first_episode=e)
        np.testing.assert_array_equal(one.x0[0], batch.x0[e])
        np.testing.assert_array_equal(one.v[0], batch.v[e])
        np.testing.assert_array_equal(one.n[0][0], batch.n[0][e])
        np.testing.assert_array_equal(one.bad[0], batch.bad[e])
    # Longer tapes extend shorter ones.
    longer = rng.draw_tapes(single, 3, 3, 40)
    np.testing.assert_array_equal(longer.v[:, :25], batch.v)
    assert np.abs(rng.draw_tapes(single, 4, 3, 25).v - batch.v).max() > 0.1
    assert np.allclose(np.linalg.norm(batch.x0[:, 2:4], axis=1), 1.0)  # unit speed


@pytest.mark.parametrize("preset,scheme", [("paper-multi", "dpcm"), ("paper-multi", "pca"), ("paper-single", "uc"),
                                           ("paper-single", "dpcm-alloc-l1")])
def test_batched_equals_one_at_a_time(preset, scheme):
    scn = scenario.load(preset)
    slots = 30
    batch, system = _run(scn, scheme, 5, 3, slots)
    for e in range(3):
        one, _ = _run(scn, scheme, 5, 1, slots, first_episode=e)
        assert float(one.cost[0]) == pytest.approx(float(batch.cost[e]), rel=1e-9)
        assert float(one.est[0]) == pytest.approx(float(batch.est[e]), rel=1e-9)
        assert len(one.codewords[0]) == len(batch.codewords[e])
        if scheme == "uc":
            # uc codewords are raw float64 y; compare their values (see test_cli for the byte-level check).
            a = np.frombuffer(bytes(one.codewords[0]), dtype=">f8")
            b = np.frombuffer(bytes(batch.codewords[e]), dtype=">f8")
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        else:
            assert one.codewords[0] == batch.codewords[e]


# ---------------------------------------------------------------- gradient


class TinyLearned(Codec):
    """Linear encoder -> tanh -> STE quantizer; dequantize -> linear decoder."""

    def __init__(self, n_y, n_z):
        super().__init__(n_y, n_z)
        g = torch.Generator().manual_seed(0)
        self.enc = (0.3 * torch.randn(n_z, n_y, generator=g, dtype=T64)).requires_grad_(True)
        self.dec = (0.3 * torch.randn(n_y, n_z, generator=g, dtype=T64)).requires_grad_(True)

    def encode(self, y, w, r, state):
        return quantize.ste_quantize(torch.tanh(y @ self.enc.T), r), state

    def decode(self, q, w, r, state):
        return kalman.Decoded(quantize.dequantize(q, r) @ self.dec.T, w), state


def test_gradient_reaches_a_learnable_encoder(single):
    codec = TinyLearned(single.sensors[0].n_y, single.sensors[0].n_z)
    system = sim.System(single, [codec], budget=6.0)
    tapes = rng.draw_tapes(single, 0, 3, 15)
    ro = sim.rollout(system, Fixed(3, 1), tapes, 15, grad=True)
    assert ro.cost.requires_grad
    ro.cost.mean().backward()
    for p in (codec.enc, codec.dec):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().max() > 0
    # Bit-exact packing still works on the straight-through indices.
    assert all(len(w) == 15 * quantize.n_bytes(3 * 3) for w in ro.codewords)


def test_no_grad_by_default(single):
    codec = TinyLearned(single.sensors[0].n_y, single.sensors[0].n_z)
    ro = sim.rollout(sim.System(single, [codec], budget=6.0), Fixed(3, 1), rng.draw_tapes(single, 0, 2, 5), 5)
    assert not ro.cost.requires_grad


# ---------------------------------------------------------------- rate policies and the virtual queue


def _policy_bits(pol, n_z, slots, batch=2):
    S = len(n_z)
    st = pol.init_state(batch)
    obs = PolicyObs(0, torch.zeros(batch, S, dtype=torch.bool), torch.zeros(batch, dtype=T64),
                             torch.zeros(batch, 8, dtype=T64), torch.zeros(batch, 8, 8, dtype=T64),
                             torch.zeros(batch, 8, dtype=T64))
    rs = []
    for t in range(slots):
        r, st = pol.act(obs._replace(t=t), st)
        assert r.dtype == torch.int64 and r.shape == (batch, S)
        rs.append(r)
    return torch.stack(rs, 1)  # (B, T, S)


@pytest.mark.parametrize("budget", [2, 4, 6, 8, 2.4, 0.4, 1, 24])
def test_equal_policy_meets_budget_multi(multi, budget):
    n_z = [s.n_z for s in multi.sensors]
    T = 500
    r = _policy_bits(policies.Equal(budget, n_z), n_z, T)
    assert r.min() >= 0 and r.max() <= scenario.MAX_BITS
    bits = r.to(T64) * torch.tensor(n_z, dtype=T64)  # (B, T, S)
    assert (budget * T / (len(n_z) * n_z[0])) % 1 == pytest.approx(0, abs=1e-9)  # whole: exact
    assert torch.equal(bits.sum((1, 2)), torch.full((2,), float(round(budget * T)), dtype=T64))
    # Split evenly: every sensor gets budget / S on average.
    torch.testing.assert_close(bits.mean(1), torch.full((2, 4), budget / 4, dtype=T64))
    # Time-sharing keeps every prefix within one element per sensor of the target.
    cum = bits.sum(-1).cumsum(1)
    target = budget * torch.arange(1, T + 1, dtype=T64)
    assert (cum - target).abs().max() <= sum(n_z)


def test_equal_policy_not_whole_is_within_one_element_per_sensor(multi):
    n_z = [s.n_z for s in multi.sensors]
    r = _policy_bits(policies.Equal(2.5, n_z), n_z, 501)  # 2.5 * 501 / 4 is not whole
    total = (r * torch.tensor(n_z)).sum((1, 2))
    assert ((total - 2.5 * 501).abs() <= sum(n_z)).all()
    assert set(r.unique().tolist()) == {0, 1}


def test_equal_policy_single_sensor_fractional(single):
    n_z = [single.sensors[0].n_z]  # 3 elements; 4 bits per slot = 4/3 bits per element
    r = _policy_bits(policies.Equal(4, n_z), n_z, 300)
    assert set(r.unique().tolist()) == {1, 2}
    assert int((r * 3).sum(1)[0]) == 4 * 300
    # Not whole: within one element (n_z bits) of the target.
    r = _policy_bits(policies.Equal(4, n_z), n_z, 301)
    assert abs(int((r * 3).sum(1)[0]) - 4 * 301) <= 3


def test_equal_policy_rejects_impossible_budgets(multi):
    n_z = [s.n_z for s in multi.sensors]
    with pytest.raises(ValueError, match="budget"):
        policies.Equal(25, n_z)  # > 6 bits per element
    with pytest.raises(ValueError, match="budget"):
        policies.Equal(-1, n_z)
    with pytest.raises(ValueError, match="rate"):
        Fixed(7, 4)


def test_rollout_bits_and_virtual_queue(multi):
    R, T = 2.5, 40  # 2.5 * 40 / 4 = 25 whole: exact average
    system, pol = assemble.build(multi, "dpcm", budget=R)
    assert system.budget == R
    ro = sim.rollout(system, pol, rng.draw_tapes(multi, 1, 2, T), T, record=True)
    m = sim.metrics(ro, 1, T)
    assert m["bits_per_slot"] == pytest.approx(R, abs=1e-12)
    assert m["bits_per_sensor"] == pytest.approx([R / 4] * 4, abs=1e-12)
    V, bits = ro.traj["V"], ro.traj["bits"]
    assert V.shape == (2, T) and bits.shape == (2, T, 4)
    assert np.all(V[:, 0] == 0)
    np.testing.assert_allclose(V[:, 1:], V[:, :-1] + bits[:, :-1].sum(-1) - R, atol=1e-12)
    assert np.ptp(V) > 0  # time-sharing makes the queue move
    # V_T = total overspend = 0 when the budget is met exactly.
    assert V[:, -1] + bits[:, -1].sum(-1) - R == pytest.approx(np.zeros(2), abs=1e-9)
    # The codewords carry exactly those bits (n_z = 1: one byte per sending sensor and slot).
    assert [len(w) for w in ro.codewords] == [int(np.count_nonzero(bits[e])) for e in range(2)]


def test_fixed_rate_queue_with_other_budget(single):
    system, pol = assemble.build(single, "dpcm", rate=3, budget=6.0)
    ro = sim.rollout(system, pol, rng.draw_tapes(single, 0, 2, 10), 10, record=True)
    np.testing.assert_allclose(ro.traj["V"][0], 3.0 * np.arange(10))  # 9 bits per slot against R = 6


# ---------------------------------------------------------------- metrics by scheme


def test_rec_mse_counts_silent_sensors_as_zero(multi):
    T = 30
    system, pol = assemble.build(multi, "none", budget=4.0)
    ro = sim.rollout(system, pol, rng.draw_tapes(multi, 2, 2, T), T, record=True)
    m = sim.metrics(ro, 2, T)
    assert m["bits_per_slot"] == 0 and m["codewords_sha256"] == sim.sha256_codewords([bytearray(), bytearray()])
    assert np.all(ro.traj["y_hat"] == 0)
    assert m["rec_mse"] == pytest.approx(float((ro.traj["y"] ** 2).mean()), rel=1e-12)


def test_dpcm_rate_zero_is_silent(single):
    system, pol = assemble.build(single, "dpcm", rate=0)
    ro = sim.rollout(system, pol, rng.draw_tapes(single, 2, 2, 20), 20, record=True)
    m = sim.metrics(ro, 2, 20)
    assert m["bits_per_slot"] == 0 and all(len(w) == 0 for w in ro.codewords)
    assert m["rec_mse"] == pytest.approx(float((ro.traj["y"] ** 2).mean()), rel=1e-12)


@pytest.mark.parametrize("scheme", ["dpcm", "dpcm-alloc", "sdp-dpcm"])
def test_lost_codewords_leave_the_codec_in_step(multi, scheme):
    """A predictive encoder re-runs a lost slot at r = 0 (the link's acknowledgement), as its decoder does. Without
    that, encoder and decoder drift apart for good: dpcm's cost was 59 522 here against 94 on a lossless link."""
    text = scenario.preset_text("paper-multi")
    lossy = scenario.parse(tomllib.loads(text.replace('sees = ["vehicle"]\nn_z = 1\n',
                                                      'sees = ["vehicle"]\nn_z = 1\nlink = { loss = "bernoulli", p = 0.3 }\n', 1)))
    T = 300
    cost = {}
    for scn in (multi, lossy):
        system, pol = assemble.build(scn, scheme, budget=8.0)
        ro = sim.rollout(system, pol, rng.draw_tapes(scn, 3, 4, T), T)
        cost[scn is lossy] = float(ro.cost.mean())
    assert cost[True] < 1.5 * cost[False]


def test_uc_none_nocontrol(single):
    T, seed = 80, 3
    out = {}
    for scheme in ("uc", "no-control", "none", "dpcm"):
        system, pol = assemble.build(single, scheme, rate=2)
        ro = sim.rollout(system, pol, rng.draw_tapes(single, seed, 3, T), T)
        out[scheme] = sim.metrics(ro, seed, T)
    uc, nc, none, dpcm = out["uc"], out["no-control"], out["none"], out["dpcm"]
    assert uc["rec_mse"] == 0.0
    assert uc["bits_per_slot"] == 64 * single.sensors[0].n_y
    assert uc["est_mse"] < 10.0
    # The estimation error does not depend on the control input.
    assert nc["est_mse"] == pytest.approx(uc["est_mse"], rel=1e-6)
    assert nc["lqr_cost"] > 5 * uc["lqr_cost"]
    # Blind filtering loses the vehicles; compressed data is between blind and uncompressed.
    assert none["est_mse"] > 20 * uc["est_mse"]
    assert uc["lqr_cost"] < dpcm["lqr_cost"] < none["lqr_cost"]
    assert uc["est_mse"] < dpcm["est_mse"] < none["est_mse"]


def test_metrics_keys_and_sem(single):
    ro, _ = _run(single, "dpcm", 0, 3, 10)
    m = sim.metrics(ro, 0, 10)
    c = ro.cost.numpy()
    assert m["lqr_cost"] == pytest.approx(c.mean())
    assert m["lqr_cost_sem"] == pytest.approx(c.std(ddof=1) / math.sqrt(3))
    assert (m["episodes"], m["slots"], m["seed"]) == (3, 10, 0)
    ro1, _ = _run(single, "dpcm", 0, 1, 10)
    assert sim.metrics(ro1, 0, 10)["lqr_cost_sem"] is None


# ---------------------------------------------------------------- theory: LQG cost


def _fixed_noise_scenario(slots=500):
    C = np.random.default_rng(0).uniform(-0.2, 0.2, (8, 8))
    return scenario.parse({
        "name": "fixed-noise", "slots": slots, "process_noise": 1.0,
        "noise": {"model": "schedule", "good": 1.0, "bad": 30.0, "segments": [{"slots": 1, "states": ["good"]}]},
        "sensors": [{"C": C.tolist(), "n_z": 8}],
    }), C


def _expected_cost_curve(p, C, W, sigma0, slots):
    """Exact E[J_t] of the uc loop (d_0 = 0, x̂_0 = x_0) by joint covariance propagation of
    the tracking deviation d = x - x_des and the a-priori estimation error."""
    F, G, Kl, Q = p.F, p.G, p.K, p.Q
    Pi = np.hstack([np.eye(4), np.zeros((4, 4))])
    P = sigma0 * np.eye(8)
    Sig = np.zeros((16, 16))
    J = np.empty(slots)
    Gv = np.vstack([np.eye(8), np.eye(8)])
    for t in range(slots):
        Kt = P @ C.T @ np.linalg.inv(C @ P @ C.T + W)
        M = np.eye(8) - Kt @ C
        U_xi = np.hstack([-Kl @ Pi, Kl @ Pi @ M])
        U_w = -Kl @ Pi @ Kt
        J[t] = np.trace(Pi @ Sig[:8, :8] @ Pi.T) + np.trace(U_xi @ Sig @ U_xi.T) + np.trace(U_w @ W @ U_w.T)
        Phi = np.block([[F - G @ Kl @ Pi, G @ Kl @ Pi @ M], [np.zeros((8, 8)), F @ M]])
        Gw = np.vstack([-G @ Kl @ Pi @ Kt, -F @ Kt])
        Sig = Phi @ Sig @ Phi.T + Gw @ W @ Gw.T + Gv @ Q @ Gv.T
        P = F @ M @ P @ F.T + Q
    return J


def test_lqg_steady_state_formula():
    scn, C = _fixed_noise_scenario()
    p = scn.plant()
    _, P_prior, _ = control.dlqe(p.F, np.eye(8), C, p.Q, np.eye(8))
    P_prior = np.asarray(P_prior)
    P_filt = P_prior - P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + np.eye(8)) @ C @ P_prior
    J_inf = np.trace(p.S) + np.trace(p.theta @ P_filt[:4, :4])
    assert J_inf == pytest.approx(129.61, abs=5e-3)
    # The exact covariance recursion converges to the same value.
    curve = _expected_cost_curve(p, C, np.eye(8), scn.sigma0, 1500)
    assert curve[-1] == pytest.approx(J_inf, rel=1e-6)


def test_uc_cost_matches_lqg_theory():
    slots, E = 500, 48
    scn, C = _fixed_noise_scenario(slots)
    system, pol = assemble.build(scn, "uc")
    ro = sim.rollout(system, pol, rng.draw_tapes(scn, 0, E, slots), slots, hash_codewords=False, record=True)
    m = sim.metrics(ro, 0, slots)
    curve = _expected_cost_curve(scn.plant(), C, np.eye(8), scn.sigma0, slots)
    # The whole episode (including the start-up transient) against its exact expectation.
    assert abs(m["lqr_cost"] - curve.mean()) < 3 * m["lqr_cost_sem"]
    # The stationary part against the steady-state LQG formula J = tr(S) + tr(Θ Σ_filt).
    steady = ro.traj["cost"][:, 100:].mean(1)
    sem = steady.std(ddof=1) / math.sqrt(E)
    assert abs(steady.mean() - 129.61) < 3 * sem
    assert sem < 5.0
    # The filter's own covariance matches the true estimation error (est_mse = tr(Σ_filt) / 8).
    P_prior = np.asarray(control.dlqe(scn.plant().F, np.eye(8), C, scn.plant().Q, np.eye(8))[1])
    P_filt = P_prior - P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + np.eye(8)) @ C @ P_prior
    err = ((ro.traj["x"] - ro.traj["x_hat"]) ** 2)[:, 100:].mean(-1)
    assert err.mean() == pytest.approx(np.trace(P_filt) / 8, rel=0.1)
