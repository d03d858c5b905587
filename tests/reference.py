"""An independent plain-numpy reference of one episode of the closed loop.

Written from the paper's equations ("Case Study: Rate-limited LQR System"),
not from scc_net's torch code: it imports nothing of scc_net's plant, Kalman
filter, codecs or simulator. What it takes from scc_net are inputs only: the
scenario (C matrices, noise levels, weights), the noise tapes of
`scc_net.core.rng.draw_tapes`, the quantizer constants `gauss_step` and the wire
format `pack`.

The loop, one slot t (the order of `scc_net.core.sim.step`):

  1. y_t^s = C^s x_t + w_t^s,  W_t^s = good·I or bad·I by the noise state;
  2. each sensor's codec turns y into what the fusion center receives;
  3. Kalman update in the textbook gain form over the stacked sensors that sent,
       K = Σ Hᵀ (H Σ Hᵀ + R)⁻¹,  x̂ = x̂⁻ + K (z − H x̂⁻),  Σ = (I − K H) Σ⁻;
  4. u_t = −K_LQR (x̂_t,ctl − x_des,t,ctl);
  5. J_t = e_tᵀ e_t q_goal + u_tᵀ u_t r_goal, e_t the TRUE deviation x_t,ctl − x_des,t,ctl;
  6. x_t+1 = F x_t + G u_t + H x_des,t + v_t,  x_des,t+1 = blkdiag(A4, A4) x_des,t;
  7. x̂_t+1|t = F x̂_t + G u_t + H x_des,t,  Σ_t+1|t = F Σ_t|t Fᵀ + q I.

F = blkdiag(A4, A4 − B4 K) folds the autonomous vehicle's own LQR on its true
state into the dynamics (G = [B4; 0], H = blkdiag(0, B4 K)).

Schemes:
  uc    y passes unchanged; H = C^s, R = W^s, z = y^s.
  dpcm  predictive coding of the Kalman innovation (as `scc_net.codecs.linear.DPCM`
        specifies it). Each sensor runs a local KF on its own decoded data (the
        encoder and the decoder run the same filter on the same data, so a
        single copy stands for both). Per slot, with the local prior x̃, Σ̃:
          S = C Σ̃ Cᵀ + W = L Lᵀ,  G = L⁻¹ C Σ̃,
          D = eigenvectors of the N_z largest eigenvalues of G Θ̄ Gᵀ
              (sign fixed by `canonical_sign`),
              Θ̄ = blkdiag(Θ/tr Θ, 0) + 0.1 I/8,  Θ = Kᵀ(r_goal I + B4ᵀ S_lqr B4)K,
          c = Dᵀ L⁻¹ (y − C x̃),  q = clip(floor(c/Δ_r) + 2^(r−1), 0, 2^r − 1),
          ĉ = (q − 2^(r−1) + ½) Δ_r,  ŷ = C x̃ + L D ĉ.
        The filter sees the projected measurement z = Dᵀ L⁻¹ ŷ with
          H = Dᵀ L⁻¹ C,  R = I − Dᵀ L⁻¹ C Σ̃ Cᵀ L⁻ᵀ D + δ_r I
        (δ_r the quantizer's MSE on a unit Gaussian); the local filter's
        control guess is u = −K(x̃_post,ctl − x_des,ctl). r = 0 sends nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg as sla

from scc_net.core.quantize import gauss_step, pack

MSE_WEIGHT = 0.1  # DPCM's weight of the plain state MSE in the direction criterion


# ---------------------------------------------------------------- plant


@dataclass
class Model:
    A: np.ndarray  # desired-state dynamics blkdiag(A4, A4)
    F: np.ndarray
    G: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    K: np.ndarray  # (2, 4) LQR gain of one vehicle
    theta: np.ndarray  # (4, 4) Kᵀ(R + Bᵀ S B)K
    q_goal: float
    r_goal: float


def model(dt: float, q: float, q_goal: float, r_goal: float) -> Model:
    A4 = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    B4 = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]], dtype=float)
    K, S_lqr, _ = control.dlqr(A4, B4, q_goal * np.eye(4), r_goal * np.eye(2))
    K, S_lqr = np.asarray(K), np.asarray(S_lqr)
    Z = np.zeros((4, 4))
    return Model(
        A=sla.block_diag(A4, A4),
        F=sla.block_diag(A4, A4 - B4 @ K),
        G=np.vstack([B4, np.zeros((4, 2))]),
        H=sla.block_diag(Z, B4 @ K),
        Q=q * np.eye(8),
        K=K,
        theta=K.T @ (r_goal * np.eye(2) + B4.T @ S_lqr @ B4) @ K,
        q_goal=q_goal,
        r_goal=r_goal,
    )


def lqr(m: Model, x_hat: np.ndarray, x_des: np.ndarray) -> np.ndarray:
    return -m.K @ (x_hat[:4] - x_des[:4])


def kf_gain_update(x: np.ndarray, P: np.ndarray, H: np.ndarray, R: np.ndarray, z: np.ndarray):
    """Textbook gain form: K = P Hᵀ (H P Hᵀ + R)⁻¹."""
    if H.shape[0] == 0:
        return x, P
    S = H @ P @ H.T + R
    Kg = np.linalg.solve(S, H @ P).T  # S symmetric: (S⁻¹ H P)ᵀ = P Hᵀ S⁻¹
    x = x + Kg @ (z - H @ x)
    P = (np.eye(len(x)) - Kg @ H) @ P
    return x, 0.5 * (P + P.T)


def kf_predict(m: Model, x: np.ndarray, P: np.ndarray, u: np.ndarray, x_des: np.ndarray):
    return m.F @ x + m.G @ u + m.H @ x_des, m.F @ P @ m.F.T + m.Q


# ---------------------------------------------------------------- quantizer (constants from scc_net)


def quant_tables(max_bits: int = 6) -> tuple[np.ndarray, np.ndarray]:
    steps = np.array([0.0] + [gauss_step(r)[0] for r in range(1, max_bits + 1)])
    mses = np.array([1.0] + [gauss_step(r)[1] for r in range(1, max_bits + 1)])
    return steps, mses


def quantize(c: np.ndarray, r: int, step: float) -> np.ndarray:
    if r == 0:
        return np.zeros_like(c)
    half = 2.0 ** (r - 1)
    return np.clip(np.floor(c / step) + half, 0.0, 2.0 * half - 1.0)


def dequantize(q: np.ndarray, r: int, step: float) -> np.ndarray:
    if r == 0:
        return np.zeros_like(q)
    return (q - 2.0 ** (r - 1) + 0.5) * step


# ---------------------------------------------------------------- DPCM, one sensor


def canonical_sign(D: np.ndarray) -> np.ndarray:
    """Each column flipped so that its largest-magnitude entry is positive.

    An eigenvector's sign is arbitrary and LAPACK builds differ (MKL in torch,
    OpenBLAS in numpy pick opposite signs for some columns), so the codeword
    indices are only defined once a sign is fixed. `scc_net.codecs.linear.DPCM` fixes
    it the same way; flipping a direction maps every index q to 2^r − 1 − q and leaves ŷ
    and the filter unchanged.
    """
    i = np.argmax(np.abs(D), axis=0)
    return D * np.where(D[i, np.arange(D.shape[1])] < 0, -1.0, 1.0)


class RefDPCM:
    def __init__(self, C: np.ndarray, n_z: int, m: Model, x0: np.ndarray, sigma0: float):
        self.C, self.n_z, self.m = C, n_z, m
        W = np.zeros((8, 8))
        W[:4, :4] = m.theta / np.trace(m.theta)
        self.weight = W + MSE_WEIGHT * np.eye(8) / 8
        self.steps, self.mses = quant_tables()
        self.x, self.P, self.x_des = x0.copy(), sigma0 * np.eye(8), x0.copy()

    def slot(self, y: np.ndarray, w: float, r: int, align: np.ndarray | None = None):
        """Encode y at r bits per element and advance the local filter.

        align: optional (n_y, n_z) directions of another implementation; only
        their signs are taken (each column of D is flipped to point their way).

        Returns (q, ŷ, H, R, z, cos): the indices, the reconstruction, the
        projected measurement the fusion center uses (None for H, R, z when
        r = 0), and min |cos| between D and `align` (1.0 without align).
        """
        C, n_y = self.C, self.C.shape[0]
        CP = C @ self.P
        CPC = CP @ C.T
        L = np.linalg.cholesky(CPC + w * np.eye(n_y))
        Li, info = sla.lapack.dtrtri(L, lower=1)  # L⁻¹ (trtri: µs; solve_triangular threads badly on tiny n)
        assert info == 0
        Gw = Li @ CP
        _, U = np.linalg.eigh(Gw @ self.weight @ Gw.T)
        D = canonical_sign(U[:, -self.n_z:])
        cos = 1.0
        if align is not None:
            dots = np.sum(D * align, axis=0)
            D = D * np.where(dots < 0, -1.0, 1.0)
            cos = float(np.min(np.abs(dots)))
        c = D.T @ Li @ (y - C @ self.x)
        step = self.steps[r]
        q = quantize(c, r, step)
        c_hat = dequantize(q, r, step)
        y_hat = C @ self.x + L @ D @ c_hat
        if r > 0:
            T = D.T @ Li  # projection of y onto the conveyed directions
            H = T @ C
            R = np.eye(self.n_z) - T @ CPC @ T.T + self.mses[r] * np.eye(self.n_z)
            z = T @ y_hat
            x_post, P_post = kf_gain_update(self.x, self.P, H, R, z)
        else:
            H = R = z = None
            x_post, P_post = self.x, self.P
        u = lqr(self.m, x_post, self.x_des)
        self.x, self.P = kf_predict(self.m, x_post, P_post, u, self.x_des)
        self.x_des = self.m.A @ self.x_des
        return q, y_hat, H, R, z, cos


# ---------------------------------------------------------------- rate schedule


def equal_schedule(n_z: list[int], budget: float, slots: int) -> np.ndarray:
    """(slots, S) bits per element of the `equal` policy: R/S bits per sensor per slot,
    time-shared by an error-diffusion counter started at s/S for sensor s."""
    S = len(n_z)
    e = np.array([budget / S / nz for nz in n_z])
    acc = np.arange(S, dtype=np.float64) / S
    out = np.empty((slots, S), dtype=np.int64)
    for t in range(slots):
        nxt = acc + e
        out[t] = (np.floor(nxt + 1e-9) - np.floor(acc + 1e-9)).astype(np.int64)
        acc = nxt
    return out


# ---------------------------------------------------------------- one episode


def run_episode(scn, tapes, episode: int, slots: int, scheme: str = "uc", rates: np.ndarray | None = None,
                align: list[np.ndarray] | None = None) -> dict:
    """One closed-loop episode.

    scn: an `scc_net.core.scenario.Scenario` (only its numbers are read); tapes: the
    `scc_net.core.rng.Tapes` of the run, row `episode`; rates: (slots, S) bits per
    element for dpcm (ignored by uc), e.g. `np.full((slots, S), 2)` or
    `equal_schedule(...)`; align: for dpcm, optional per sensor (slots, n_y, n_z)
    directions of another implementation whose signs D adopts (see `RefDPCM.slot`).

    Returns mean cost, est_mse, rec_mse (per sensor, (S,)) over the slots, the
    per-slot costs, and for dpcm the indices q[s] (slots, n_z), the wire bytes
    (every slot's sensors' `pack`ed codewords, in order) and align_cos (min |cos|
    between D and the aligned directions).
    """
    if scheme not in ("uc", "dpcm"):
        raise ValueError(scheme)
    lost = getattr(tapes, "lost", None)
    if any(sen.link.delay for sen in scn.sensors) or (lost is not None and lost[episode].any()):
        raise NotImplementedError("the reference models ideal links only (no loss, no delay)")
    veh = scn.objects[0]  # the paper's scene: both vehicles share q I, q_goal I, r_goal I
    m = model(scn.dt, float(veh.W[0, 0]), float(veh.Q[0, 0]), float(veh.R[0, 0]))
    sensors = [(np.asarray(s.C, dtype=float), s.n_z) for s in scn.sensors]
    S = len(sensors)
    x = np.array(tapes.x0[episode], dtype=float)
    x_des = x.copy()
    x_hat, P = x.copy(), scn.sigma0 * np.eye(8)  # prior x̂_0|-1, Σ_0|-1
    codecs = [RefDPCM(C, nz, m, x, scn.sigma0) for C, nz in sensors] if scheme == "dpcm" else None
    if scheme == "dpcm" and rates is None:
        raise ValueError("dpcm needs rates")
    costs = np.empty(slots)
    est = np.empty(slots)
    rec = np.empty((slots, S))
    qs = [np.empty((slots, nz)) for _, nz in sensors] if codecs else None
    words = bytearray()
    align_cos = 1.0
    for t in range(slots):
        Hs, Rs, zs = [], [], []
        for s, (C, nz) in enumerate(sensors):
            w = scn.noise.bad if tapes.bad[episode, t, s] else scn.noise.good
            y = C @ x + np.sqrt(w) * tapes.n[s][episode, t]
            if codecs is None:
                Hs.append(C), Rs.append(w * np.eye(len(y))), zs.append(y)
                y_hat = y
            else:
                r = int(rates[t, s])
                q, y_hat, H, R, z, cos = codecs[s].slot(y, w, r, None if align is None else align[s][t])
                align_cos = min(align_cos, cos)
                qs[s][t] = q
                words += pack(np.rint(q).astype(np.int64), r)
                if r > 0:
                    Hs.append(H), Rs.append(R), zs.append(z)
                else:
                    y_hat = np.zeros_like(y)
            rec[t, s] = np.mean((y - y_hat) ** 2)
        if Hs:
            x_hat, P = kf_gain_update(x_hat, P, np.vstack(Hs), sla.block_diag(*Rs), np.concatenate(zs))
        u = lqr(m, x_hat, x_des)
        e = x[:4] - x_des[:4]
        costs[t] = m.q_goal * e @ e + m.r_goal * u @ u
        est[t] = np.mean((x - x_hat) ** 2)
        x_next = m.F @ x + m.G @ u + m.H @ x_des + tapes.v[episode, t]
        x_hat, P = kf_predict(m, x_hat, P, u, x_des)
        x, x_des = x_next, m.A @ x_des
    return {
        "cost": costs.mean(),
        "est_mse": est.mean(),
        "rec_mse": rec.mean(0),
        "costs": costs,
        "q": [q.astype(np.int64) for q in qs] if qs else None,
        "codewords": bytes(words) if codecs else None,
        "align_cos": align_cos,
    }
