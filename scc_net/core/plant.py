"""The plant: two double-integrator vehicles (paper, "LQR Parameter").

State x = [x_ctl; x_unctl], each [p_x, p_y, v_x, v_y]. The remotely controlled
vehicle (ctl) gets u_ctl from the controller; the autonomous vehicle (unctl)
applies its own LQR on its *true* state, u_unctl = -K (x_unctl - x_des_unctl).

Decision (documented once, used everywhere): because u_unctl is a known function
of the autonomous vehicle's state and its desired trajectory, we fold it into the
dynamics,

    x_{t+1} = F x_t + G u_ctl,t + H x_des,t + v_t,
    F = blkdiag(A4, A4 - B4 K),  G = [B4; 0],  H = blkdiag(0, B4 K),

so the plant and the Kalman filter share one exact model (the filter knows the
autonomous vehicle's control law, as a digital twin would). The desired states
evolve as x_des,t+1 = A x_des,t with A = blkdiag(A4, A4).

LQR gains come from `control.dlqr` on the controlled vehicle's 4-d subsystem:
the joint 8-d system has the autonomous vehicle's unit-circle modes, which u_ctl
cannot reach, so a joint DARE fails.
"""
from __future__ import annotations

import control
import numpy as np
import scipy.linalg as sla
import torch

N_X = 8  # joint state dimension
N_X_CTL = 4


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A4, B4 of a planar double integrator with step dt."""
    A4 = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    B4 = np.array([[0.5 * dt**2, 0], [0, 0.5 * dt**2], [dt, 0], [0, dt]], dtype=float)
    return A4, B4


class Plant:
    """Matrices of the two-vehicle plant and its LQR design (numpy float64; `.t` holds torch copies)."""

    def __init__(self, dt: float = 0.1, q: float = 1.0, q_goal: float = 1.0, r_goal: float = 1.0):
        self.dt, self.q, self.q_goal, self.r_goal = dt, q, q_goal, r_goal
        A4, B4 = double_integrator(dt)
        K, S, _ = control.dlqr(A4, B4, q_goal * np.eye(4), r_goal * np.eye(2))
        self.A4, self.B4 = A4, B4
        self.K, self.S = np.asarray(K), np.asarray(S)
        Z4, Z42 = np.zeros((4, 4)), np.zeros((4, 2))
        self.A = sla.block_diag(A4, A4)
        self.F = sla.block_diag(A4, A4 - B4 @ self.K)
        self.G = np.vstack([B4, Z42])
        self.H = sla.block_diag(Z4, B4 @ self.K)
        self.Q = q * np.eye(N_X)
        # Θ = Kᵀ(R_goal + Bᵀ S B)K: the cost weight of the controller's estimation error.
        self.theta = self.K.T @ (r_goal * np.eye(2) + B4.T @ self.S @ B4) @ self.K
        names = ("A", "F", "G", "H", "Q", "K")
        self.t = {k: torch.as_tensor(getattr(self, k), dtype=torch.float64) for k in names}


def mv(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """M x for a batch of vectors x (..., n).

    A batched matrix-vector product, not `x @ M.T`: a 2-D GEMM's summation order
    depends on the batch size, and episode e must give the same bits whether it
    runs alone or in a batch of 1024 (uc codewords are raw float64).
    """
    return (M @ x.unsqueeze(-1)).squeeze(-1)


def lqr_control(x_hat: torch.Tensor, x_des: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """u_ctl = -K (x̂_ctl - x_des_ctl).

    The paper writes u = -K x̂; tracking a moving reference needs the deviation.
    """
    return -mv(K, x_hat[..., :N_X_CTL] - x_des[..., :N_X_CTL])


def plant_step(
    x: torch.Tensor, x_des: torch.Tensor, u_ctl: torch.Tensor, v: torch.Tensor, m: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """One slot of the true plant: (x_{t+1}, x_des,t+1)."""
    x_next = mv(m["F"], x) + mv(m["G"], u_ctl) + mv(m["H"], x_des) + v
    return x_next, mv(m["A"], x_des)


def stage_cost(
    x: torch.Tensor, x_des: torch.Tensor, u_ctl: torch.Tensor, q_goal: float, r_goal: float
) -> torch.Tensor:
    """J_t = e_tᵀ Q_goal e_t + u_tᵀ R_goal u_t with e_t the TRUE deviation of the controlled vehicle."""
    e = x[..., :N_X_CTL] - x_des[..., :N_X_CTL]
    return q_goal * (e * e).sum(-1) + r_goal * (u_ctl * u_ctl).sum(-1)
