"""Core numerics: LQR design, Kalman fusion, quantizers and codeword packing."""
from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg as sla
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from scc_net.core import kalman
from scc_net.core import quantize
from scc_net.core import plant as plant_mod
from scc_net.core import scenario
from scc_net.core.plant import Plant, double_integrator, lqr_control, plant_step, stage_cost

T64 = torch.float64
# Tiny batched 8x8 algebra: one intra-op thread is much faster on a small, shared machine.
torch.set_num_threads(1)


# ---------------------------------------------------------------- plant / LQR


def test_lqr_gain_matches_dlqr_on_4d_subsystem():
    p = plant_mod.paper()
    A4, B4 = double_integrator(0.1)
    K, S, _ = control.dlqr(A4, B4, np.eye(4), np.eye(2))
    np.testing.assert_allclose(p.K, K, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(p.S, S, rtol=1e-12, atol=1e-12)
    # Independently of python-control: the DARE solution and its gain.
    S2 = sla.solve_discrete_are(A4, B4, np.eye(4), np.eye(2))
    K2 = np.linalg.solve(np.eye(2) + B4.T @ S2 @ B4, B4.T @ S2 @ A4)
    np.testing.assert_allclose(p.K, K2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(p.S, S2, rtol=1e-9, atol=1e-9)
    # The paper's gain (dt = 0.1, Q_goal = I, R_goal = I).
    np.testing.assert_allclose(p.K, [[0.917, 0, 1.636, 0], [0, 0.917, 0, 1.636]], atol=1e-3)
    # Closed loop of the controlled vehicle is stable.
    assert np.abs(np.linalg.eigvals(A4 - B4 @ p.K)).max() < 1.0


def test_lqr_weights_change_the_gain():
    p1, p2 = plant_mod.paper(q_goal=1.0, r_goal=1.0), plant_mod.paper(q_goal=1.0, r_goal=10.0)
    assert np.abs(p2.K).max() < np.abs(p1.K).max()  # costlier control -> smaller gain
    K, _, _ = control.dlqr(*plant_mod.double_integrator(0.1), np.eye(4), 10.0 * np.eye(2))
    np.testing.assert_allclose(p2.K, K, rtol=1e-12)


def test_plant_matrices_fold_the_autonomous_lqr():
    p = plant_mod.paper()
    (A4, B4), K = plant_mod.double_integrator(p.dt), p.K
    np.testing.assert_allclose(p.F, sla.block_diag(A4, A4 - B4 @ K))
    np.testing.assert_allclose(p.G, np.vstack([B4, np.zeros((4, 2))]))
    np.testing.assert_allclose(p.H, sla.block_diag(np.zeros((4, 4)), B4 @ K))
    np.testing.assert_allclose(p.theta, K.T @ (np.eye(2) + B4.T @ p.S @ B4) @ K)
    np.testing.assert_allclose(p.Q, np.eye(8))  # q = 1


def test_plant_step_equals_explicit_two_vehicle_dynamics():
    """plant_step with the folded F, H equals both vehicles simulated with their own inputs."""
    p = plant_mod.paper()
    g = np.random.default_rng(1)
    x, x_des, u, v = (torch.as_tensor(g.standard_normal(s)) for s in [(5, 8), (5, 8), (5, 2), (5, 8)])
    x_next, x_des_next = plant_step(x, x_des, u, v, p.t)
    A4, B4, K = (torch.as_tensor(a) for a in (*plant_mod.double_integrator(p.dt), p.K))
    u_unctl = -(x[:, 4:] - x_des[:, 4:]) @ K.T
    ctl = x[:, :4] @ A4.T + u @ B4.T + v[:, :4]
    unctl = x[:, 4:] @ A4.T + u_unctl @ B4.T + v[:, 4:]
    torch.testing.assert_close(x_next, torch.cat([ctl, unctl], -1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(x_des_next, torch.cat([x_des[:, :4] @ A4.T, x_des[:, 4:] @ A4.T], -1))


def test_lqr_control_and_stage_cost():
    p = plant_mod.paper()
    g = np.random.default_rng(2)
    x_hat, x_des, x = (torch.as_tensor(g.standard_normal((3, 8))) for _ in range(3))
    u = lqr_control(x_hat, x_des, p.t)
    torch.testing.assert_close(u, -(x_hat[:, :4] - x_des[:, :4]) @ p.t["K"].T)
    # The autonomous vehicle's estimate does not enter u_ctl.
    x_hat2 = x_hat.clone()
    x_hat2[:, 4:] += 100.0
    torch.testing.assert_close(lqr_control(x_hat2, x_des, p.t), u)
    p = plant_mod.paper(q_goal=2.0, r_goal=3.0)
    u = lqr_control(x_hat, x_des, p.t)
    J = stage_cost(x, x_des, u, p.t)
    e = (x - x_des)[:, :4]
    torch.testing.assert_close(J, 2.0 * (e * e).sum(-1) + 3.0 * (u * u).sum(-1))


# ---------------------------------------------------------------- Kalman filter


def _kf_prior_fixed_point(p: Plant, Cs, ws, sent=None, steps=600):
    """Iterate predict/update with fixed noise; return the a-priori covariance (8, 8)."""
    m = p.t
    C = [torch.as_tensor(c, dtype=T64) for c in Cs]
    x = torch.zeros(1, 8, dtype=T64)
    P = 1e-4 * torch.eye(8, dtype=T64)[None]
    u = torch.zeros(1, 2, dtype=T64)
    if sent is None:
        sent = [True] * len(Cs)
    g = np.random.default_rng(0)
    for _ in range(steps):
        meas = [kalman.Decoded(torch.as_tensor(g.standard_normal((1, c.shape[0]))), torch.full((1, c.shape[0]), w, dtype=T64))
                for c, w in zip(Cs, ws)]
        x, P = kalman.kf_update(x, P, C, meas, [torch.tensor([s]) for s in sent])
        x, P = kalman.kf_predict(x, P, u, torch.zeros(1, 8, dtype=T64), m)
    return P[0].numpy()


def _dlqe_prior(p: Plant, C: np.ndarray, W: np.ndarray) -> np.ndarray:
    _, P, _ = control.dlqe(p.F, np.eye(8), C, p.Q, W)
    return np.asarray(P)


@pytest.mark.parametrize("state", ["good", "bad"])
def test_kf_steady_state_matches_dlqe_single_sensor(state):
    scn = scenario.load("paper-single")
    p = scn.plant()
    C = scn.sensors[0].C
    w = getattr(scn.noise, state)
    P = _kf_prior_fixed_point(p, [C], [w])
    P_ref = _dlqe_prior(p, C, w * np.eye(C.shape[0]))
    np.testing.assert_allclose(P, P_ref, rtol=1e-8, atol=1e-8 * np.abs(P_ref).max())


def test_kf_steady_state_two_sensors_block_diagonal_W():
    scn = scenario.load("paper-multi")
    p = scn.plant()
    C1, C2 = scn.sensors[0].C, scn.sensors[2].C  # one sees ctl, one sees unctl
    g, b = scn.noise.good, scn.noise.bad
    P = _kf_prior_fixed_point(p, [C1, C2], [g, b])
    W = sla.block_diag(g * np.eye(C1.shape[0]), b * np.eye(C2.shape[0]))
    P_ref = _dlqe_prior(p, np.vstack([C1, C2]), W)
    np.testing.assert_allclose(P, P_ref, rtol=1e-8, atol=1e-8 * np.abs(P_ref).max())
    # A different W must give a different covariance (the comparison has teeth).
    P_swap = _dlqe_prior(p, np.vstack([C1, C2]), sla.block_diag(b * np.eye(20), g * np.eye(20)))
    assert np.abs(P_swap - P).max() > 1e-3


def test_kf_masked_sensor_equals_single_sensor_filter():
    scn = scenario.load("paper-single")
    p = scn.plant()
    C = scn.sensors[0].C
    C_other = np.random.default_rng(5).uniform(-1, 1, (6, 8))
    P_masked = _kf_prior_fixed_point(p, [C, C_other], [1.0, 0.01], sent=[True, False], steps=300)
    P_single = _kf_prior_fixed_point(p, [C], [1.0], steps=300)
    np.testing.assert_allclose(P_masked, P_single, rtol=1e-10, atol=1e-12)
    P_both = _kf_prior_fixed_point(p, [C, C_other], [1.0, 0.01], steps=300)
    assert np.trace(P_both) < 0.9 * np.trace(P_single)


def test_kf_masked_sensor_per_batch_row():
    """The mask acts per episode: a row with sent=False ignores that sensor's (garbage) data."""
    g = np.random.default_rng(7)
    C = [torch.as_tensor(g.standard_normal((3, 8))), torch.as_tensor(g.standard_normal((4, 8)))]
    x = torch.as_tensor(g.standard_normal((2, 8)))
    A = g.standard_normal((8, 8))
    P = torch.as_tensor(A @ A.T + np.eye(8)).expand(2, 8, 8)
    y0 = torch.as_tensor(g.standard_normal((2, 3)))
    y1 = torch.as_tensor(g.standard_normal((2, 4)))
    y1_garbage = y1.clone()
    y1_garbage[1] = 1e6
    meas = [kalman.Decoded(y0, torch.ones(2, 3, dtype=T64)), kalman.Decoded(y1_garbage, torch.ones(2, 4, dtype=T64))]
    sent = [torch.tensor([True, True]), torch.tensor([True, False])]
    xb, Pb = kalman.kf_update(x, P, C, meas, sent)
    x1, P1 = kalman.kf_update(x[1:], P[1:], C[:1], [kalman.Decoded(y0[1:], meas[0].w_hat[1:])], [sent[0][1:]])
    torch.testing.assert_close(xb[1:], x1, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(Pb[1:], P1, rtol=1e-10, atol=1e-10)
    xa, _ = kalman.kf_update(x[:1], P[:1], C, [kalman.Decoded(m.y_hat[:1], m.w_hat[:1]) for m in meas],
                             [torch.tensor([True])] * 2)
    torch.testing.assert_close(xb[:1], xa, rtol=1e-10, atol=1e-10)


def _gain_form(x, P, C, W, y):
    S = C @ P @ C.T + W
    K = P @ C.T @ np.linalg.inv(S)
    return x + K @ (y - C @ x), (np.eye(len(x)) - K @ C) @ P


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kf_information_form_equals_gain_form(seed):
    g = np.random.default_rng(seed)
    n_y = [3, 5]
    Cs = [g.standard_normal((n, 8)) for n in n_y]
    ws = [g.uniform(0.2, 3.0, n) for n in n_y]
    ys = [g.standard_normal(n) for n in n_y]
    A = g.standard_normal((8, 8))
    P = A @ A.T + 0.5 * np.eye(8)
    x = g.standard_normal(8)
    x_ref, P_ref = _gain_form(x, P, np.vstack(Cs), np.diag(np.concatenate(ws)), np.concatenate(ys))
    meas = [kalman.Decoded(torch.as_tensor(y)[None], torch.as_tensor(w)[None]) for y, w in zip(ys, ws)]
    xk, Pk = kalman.kf_update(torch.as_tensor(x)[None], torch.as_tensor(P)[None], [torch.as_tensor(c) for c in Cs],
                              meas, [torch.tensor([True])] * 2)
    np.testing.assert_allclose(xk[0].numpy(), x_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Pk[0].numpy(), P_ref, rtol=1e-9, atol=1e-9)


def test_kf_update_of_a_singular_prior_equals_gain_form_and_spares_the_other_rows():
    """A prior LAPACK cannot invert (here exactly singular: x0 − x1 known; in a lost loop, an unstable mode's
    variance past float64's precision, which fails on some BLAS kernels only) is updated without Σ⁻¹, equal to
    the gain form, and leaves the batch's other rows bit for bit as they are alone."""
    g = np.random.default_rng(5)
    P_sing = np.array([[1.0, 1, 0, 0], [1, 1, 0, 0], [0, 0, 2, 0], [0, 0, 0, 3]])
    A = g.standard_normal((4, 4))
    P_ok = A @ A.T + np.eye(4)
    C, w = g.standard_normal((2, 4)), np.array([0.5, 0.7])
    P = torch.as_tensor(np.stack([P_ok, P_sing]))
    sent = [torch.tensor([True, True])]
    Pk, _ = kalman.kf_info(P, [torch.as_tensor(C)], [torch.as_tensor(np.stack([w, w]))], ["diag"], sent)
    for row, P_ref in ((0, P_ok), (1, P_sing)):
        np.testing.assert_allclose(Pk[row].numpy(), _gain_form(np.zeros(4), P_ref, C, np.diag(w), np.zeros(2))[1],
                                   rtol=1e-9, atol=1e-12)
    alone, _ = kalman.kf_info(P[:1], [torch.as_tensor(C)], [torch.as_tensor(w[None])], ["diag"], [sent[0][:1]])
    assert torch.equal(Pk[:1], alone)
    inv = kalman.inverse(P)
    assert torch.equal(inv[0], torch.linalg.inv(P[0])) and torch.isfinite(inv[1]).all()


def test_kf_full_precision_equals_gain_form_with_full_W():
    """Decoded.precision (a full Λ) equals the gain form with W = Λ⁻¹ (correlated noise)."""
    g = np.random.default_rng(11)
    C = g.standard_normal((4, 8))
    B = g.standard_normal((4, 4))
    W = B @ B.T + 0.3 * np.eye(4)
    A = g.standard_normal((8, 8))
    P = A @ A.T + np.eye(8)
    x, y = g.standard_normal(8), g.standard_normal(4)
    x_ref, P_ref = _gain_form(x, P, C, W, y)
    d = kalman.Decoded(torch.as_tensor(y)[None], torch.ones(1, 4, dtype=T64), torch.as_tensor(np.linalg.inv(W))[None])
    xk, Pk = kalman.kf_update(torch.as_tensor(x)[None], torch.as_tensor(P)[None], [torch.as_tensor(C)], [d],
                              [torch.tensor([True])])
    np.testing.assert_allclose(xk[0].numpy(), x_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Pk[0].numpy(), P_ref, rtol=1e-9, atol=1e-9)


def test_kf_predict():
    p = plant_mod.paper()
    g = np.random.default_rng(3)
    x, xd = torch.as_tensor(g.standard_normal((2, 8))), torch.as_tensor(g.standard_normal((2, 8)))
    u = torch.as_tensor(g.standard_normal((2, 2)))
    A = g.standard_normal((8, 8))
    P = torch.as_tensor(A @ A.T)
    xp, Pp = kalman.kf_predict(x, P, u, xd, p.t)
    torch.testing.assert_close(xp, x @ p.t["F"].T + u @ p.t["G"].T + xd @ p.t["H"].T)
    torch.testing.assert_close(Pp, torch.as_tensor(p.F @ P.numpy() @ p.F.T + p.Q))


# ---------------------------------------------------------------- packing


@settings(max_examples=150, deadline=None)
@given(r=st.integers(0, 6), n_z=st.integers(1, 8), data=st.data())
def test_pack_roundtrip(r, n_z, data):
    q = np.array(data.draw(st.lists(st.integers(0, (1 << r) - 1), min_size=n_z, max_size=n_z)), dtype=np.int64)
    b = quantize.pack(q, r)
    n_bits = n_z * r
    assert isinstance(b, bytes)
    assert len(b) == (n_bits + 7) // 8
    np.testing.assert_array_equal(quantize.unpack(b, n_z, r), q)
    # padding bits are zero
    bits = np.unpackbits(np.frombuffer(b, dtype=np.uint8))
    assert not bits[n_bits:].any()
    # MSB first, element after element
    expected = "".join(format(int(v), f"0{r}b") for v in q) if r else ""
    assert "".join(map(str, bits[:n_bits])) == expected
    # wrong length is rejected
    with pytest.raises(ValueError):
        quantize.unpack(b + b"\x00", n_z, r)
    if b:
        with pytest.raises(ValueError):
            quantize.unpack(b[:-1], n_z, r)
    # non-zero padding is rejected
    if n_bits % 8:
        bad = bytearray(b)
        bad[-1] |= 1
        with pytest.raises(ValueError, match="padding"):
            quantize.unpack(bytes(bad), n_z, r)


def test_pack_known_values():
    assert quantize.pack(np.array([1]), 1) == b"\x80"
    assert quantize.pack(np.array([5, 3]), 3) == bytes([0b10101100])
    assert quantize.pack(np.array([63, 0, 63]), 6) == bytes([0b11111100, 0b00001111, 0b11000000])
    assert quantize.pack(np.array([0, 0, 0]), 0) == b""
    with pytest.raises(ValueError):
        quantize.pack(np.array([4]), 2)
    with pytest.raises(ValueError):
        quantize.pack(np.array([-1]), 2)


@settings(max_examples=60, deadline=None)
@given(n_z=st.integers(1, 8), B=st.integers(1, 12), seed=st.integers(0, 2**32 - 1))
def test_pack_rows_equals_pack_row_by_row(n_z, B, seed):
    g = np.random.default_rng(seed)
    r = g.integers(0, 7, B)
    q = np.stack([g.integers(0, 1 << int(rv), n_z) for rv in r])
    rows = quantize.pack_rows(q.astype(np.float64), r)
    assert rows == [quantize.pack(q[i], int(r[i])) for i in range(B)]


# ---------------------------------------------------------------- quantizers


@pytest.mark.parametrize("r_val", [0, 1, 2, 3, 4, 5, 6])
def test_ste_quantize_values_and_gradient(r_val):
    g = torch.Generator().manual_seed(r_val)
    z = (torch.rand(16, 5, generator=g, dtype=T64) * 1.98 - 0.99).requires_grad_(True)
    r = torch.full((16,), r_val, dtype=torch.int64)
    q = quantize.ste_quantize(z, r)
    levels = 2**r_val - 1
    qv = q.detach()
    assert torch.equal(qv, torch.round(qv))
    assert qv.min() >= 0 and qv.max() <= levels
    q.sum().backward()
    torch.testing.assert_close(z.grad, torch.full_like(z, levels / 2))
    zh = quantize.dequantize(qv, r)
    if r_val == 0:
        assert torch.equal(qv, torch.zeros_like(qv)) and torch.equal(zh, torch.zeros_like(zh))
    else:
        assert (zh - z.detach()).abs().max() <= 1.0 / levels + 1e-12  # half of the step 2/levels
        assert zh.min() >= -1 and zh.max() <= 1


def test_ste_quantize_per_row_rates_and_clamping():
    z = torch.tensor([[-5.0, 5.0], [-1.0, 1.0], [0.1, -0.1]], dtype=T64)
    r = torch.tensor([3, 1, 0])
    q = quantize.ste_quantize(z, r)
    assert q.tolist() == [[0.0, 7.0], [0.0, 1.0], [0.0, 0.0]]
    torch.testing.assert_close(quantize.dequantize(q, r), torch.tensor([[-1.0, 1.0], [-1.0, 1.0], [0.0, 0.0]], dtype=T64))


# Max (1960), Table II: optimal uniform quantizer for N(0, 1), N = 2..64 levels.
MAX_STEP = {1: 1.596, 2: 0.9957, 3: 0.5860, 4: 0.3352, 5: 0.1881, 6: 0.1041}
MAX_MSE = {1: 0.3634, 2: 0.1188, 3: 0.03744, 4: 0.01154, 5: 0.00349, 6: 0.001035}


@pytest.mark.parametrize("r", range(1, 7))
def test_gauss_step_matches_max_table(r):
    step, mse = quantize.gauss_step(r)
    assert step == pytest.approx(MAX_STEP[r], abs=1e-3)
    assert mse == pytest.approx(MAX_MSE[r], rel=1e-2)


def test_gauss_step_zero_bits_and_tables():
    assert quantize.gauss_step(0) == (float("inf"), 1.0)
    steps, mses = quantize.gauss_tables(6)
    assert steps[0] == 0 and mses[0] == 1.0
    assert (mses[1:] < mses[:-1]).all()


def test_gauss_quantizer_mse_monte_carlo():
    """The quantizer with the tabled step achieves the tabled MSE on N(0,1) samples."""
    steps, mses = quantize.gauss_tables(6)
    c = torch.as_tensor(np.random.default_rng(0).standard_normal((20000, 1)))
    for rv in (1, 3, 6):
        r = torch.full((c.shape[0],), rv)
        q = quantize.gauss_quantize(c, r, steps)
        assert q.min() >= 0 and q.max() <= 2**rv - 1 and torch.equal(q, torch.round(q))
        err = ((quantize.gauss_dequantize(q, r, steps) - c) ** 2).mean().item()
        assert err == pytest.approx(mses[rv].item(), rel=0.05)
