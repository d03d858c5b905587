"""The plant: a scene of objects with linear dynamics, joined block-diagonally.

Each object i has x_i' = A_i x_i + B_i u_i + v_i. A controlled object's u_i comes from the
controller; an autonomous object with policy "lqr" applies its own LQR on its *true* state,
u_i = -K_i (x_i - x_des,i), and one with policy "none" has no input. Because an autonomous
object's control is a known function of its state and reference, it is folded into the
dynamics, so the plant and the Kalman filter share one exact model (the digital twin knows
the autonomous objects' laws, as the paper's does for its autonomous vehicle):

    x_{t+1} = F x_t + G u_t + H x_des,t + v_t,   v_t ~ N(0, W),
    F = blkdiag(A_i, or A_i - B_i K_i for lqr autonomous objects),
    G = the controlled objects' B_i (rows: their states; columns: their inputs, in file order),
    H = blkdiag(0, or B_i K_i for lqr autonomous objects).

References evolve as x_des,t+1 = A x_des,t with A = blkdiag(A_i): "free" starts at x_0 (the
paper's: each vehicle's free motion), "zero" at 0 (regulation).

The controller is `control.dlqr` on the controlled objects' joint subsystem: the scene's other
modes are out of u's reach, so a joint DARE over all of x would fail. The stage cost is
J_t = e_tᵀ Q_c e_t + u_tᵀ R_c u_t with e_t the controlled objects' TRUE deviation.

The paper's case study is the scene of two double integrators, one controlled and one
autonomous under the same LQR (`scenario` presets paper-single and paper-multi).
"""
from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg as sla
import torch

from scc_net.core.layout import PLANAR


@dataclass(frozen=True, eq=False)
class Object:
    """One object of the scene, in discrete time (one slot)."""

    name: str
    controlled: bool
    A: np.ndarray  # (n, n)
    B: np.ndarray  # (n, m); m = 0 for an autonomous object without a policy
    Q: np.ndarray  # (n, n) LQR weight on the deviation from the reference
    R: np.ndarray  # (m, m) LQR input weight
    W: np.ndarray  # (n, n) process noise covariance
    x0: np.ndarray  # (n,) initial mean
    x0_cov: np.ndarray  # (n, n)
    policy: str = "lqr"  # autonomous objects: "lqr" or "none"
    reference: str = "free"  # "free" or "zero"
    dynamics: str = "lti"  # the built-in it came from, for the viewer ("lti" otherwise)
    speed: float | None = None  # planar objects: an initial speed with a uniform random heading (paper)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def planar(self) -> bool:
        return self.dynamics in PLANAR

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Object) and self.same(other)

    __hash__ = None  # type: ignore[assignment]  # arrays: equal by value, not hashable

    def same(self, other: "Object") -> bool:
        arrays = ("A", "B", "Q", "R", "W", "x0", "x0_cov")
        scalars = ("name", "controlled", "policy", "reference", "dynamics", "speed")
        return all(getattr(self, k) == getattr(other, k) for k in scalars) and all(
            np.array_equal(getattr(self, k), getattr(other, k)) for k in arrays)


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A, B of a planar double integrator, state [p_x, p_y, v_x, v_y], input acceleration, step dt."""
    A = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    B = np.array([[0.5 * dt**2, 0], [0, 0.5 * dt**2], [dt, 0], [0, dt]], dtype=float)
    return A, B


def integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A, B of a planar integrator, state [p_x, p_y], input velocity (a random walk without one)."""
    return np.eye(2), dt * np.eye(2)


def cartpole(dt: float, mass_cart: float = 1.0, mass_pole: float = 0.1, length: float = 0.5,
             g: float = 9.81) -> tuple[np.ndarray, np.ndarray]:
    """A, B of a cart-pole linearised about the upright, state [p, p_dot, theta, theta_dot], input the force
    on the cart; a point mass at `length` on a massless rod, discretised by zero-order hold (`control.c2d`).
    Upright, the pole has one unstable mode, exp(dt sqrt((M + m) g / (M l)))."""
    M, m, l = mass_cart, mass_pole, length
    Ac = np.array([[0, 1, 0, 0], [0, 0, -m * g / M, 0], [0, 0, 0, 1], [0, 0, (M + m) * g / (M * l), 0]], dtype=float)
    Bc = np.array([[0], [1 / M], [0], [-1 / (M * l)]], dtype=float)
    return zoh(Ac, Bc, dt)


def zoh(Ac: np.ndarray, Bc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (Ac, Bc) held for dt: `control.c2d` with zero-order hold."""
    n, m = Bc.shape
    sysd = control.c2d(control.ss(Ac, Bc, np.zeros((1, n)), np.zeros((1, m))), dt, method="zoh")
    return np.asarray(sysd.A, dtype=float), np.asarray(sysd.B, dtype=float)


def blocks(sizes: list[int]) -> list[slice]:
    """Consecutive slices of the given sizes."""
    out, k = [], 0
    for n in sizes:
        out.append(slice(k, k + n))
        k += n
    return out


def _index(idx: np.ndarray) -> slice | torch.Tensor:
    """A contiguous index set as a slice (a view, and the same bits as the paper's [:4]); otherwise a tensor."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return torch.as_tensor(idx, dtype=torch.long)


class Plant:
    """The scene's joint matrices and its LQR design (numpy float64; `.t` holds torch copies).

    n_x, n_u: state and control sizes; `slices[i]`: object i's states; `ctl`: the controlled states'
    indices (numpy); K (n_u, n_ctl), S the DARE's solution and Θ = Kᵀ(R_c + B_cᵀ S B_c)K the cost
    weight of the controller's estimation error, all over the controlled states; `theta_x` is Θ placed
    in the joint (n_x, n_x)."""

    def __init__(self, objects: tuple[Object, ...], dt: float):
        self.objects, self.dt = tuple(objects), dt
        self.slices = blocks([o.n for o in objects])
        self.n_x = sum(o.n for o in objects)
        ctl = [o for o in objects if o.controlled]
        self.n_u = sum(o.m for o in ctl)
        self.ctl = np.concatenate([np.arange(sl.start, sl.stop) for o, sl in zip(objects, self.slices)
                                   if o.controlled]).astype(np.int64)
        self.A = sla.block_diag(*(o.A for o in objects))
        A_c, B_c = sla.block_diag(*(o.A for o in ctl)), sla.block_diag(*(o.B for o in ctl))
        self.Q_c, self.R_c = sla.block_diag(*(o.Q for o in ctl)), sla.block_diag(*(o.R for o in ctl))
        K, S, _ = control.dlqr(A_c, B_c, self.Q_c, self.R_c)
        self.A_c, self.B_c, self.K, self.S = A_c, B_c, np.asarray(K), np.asarray(S)
        F, H = [], []
        self.G = np.zeros((self.n_x, self.n_u))
        j = 0
        for o, sl in zip(objects, self.slices):
            if o.controlled:
                F.append(o.A), H.append(np.zeros((o.n, o.n)))
                self.G[sl, j:j + o.m] = o.B
                j += o.m
            elif o.policy == "lqr":
                Ki = np.asarray(control.dlqr(o.A, o.B, o.Q, o.R)[0])
                F.append(o.A - o.B @ Ki), H.append(o.B @ Ki)
            else:
                F.append(o.A), H.append(np.zeros((o.n, o.n)))
        self.F, self.H = sla.block_diag(*F), sla.block_diag(*H)
        self.Q = sla.block_diag(*(o.W for o in objects))  # process noise covariance (the filter's Q)
        self.theta = self.K.T @ (self.R_c + B_c.T @ self.S @ B_c) @ self.K
        self.theta_x = np.zeros((self.n_x, self.n_x))
        self.theta_x[np.ix_(self.ctl, self.ctl)] = self.theta
        self.free = np.concatenate([np.full(o.n, o.reference == "free") for o in objects])
        names = ("A", "F", "G", "H", "Q", "K", "Q_c", "R_c")
        self.t = {k: torch.as_tensor(getattr(self, k), dtype=torch.float64) for k in names}
        self.t["ctl"] = _index(self.ctl)  # an index, not a matrix: x[..., ctl]

    def x_des0(self, x0: torch.Tensor) -> torch.Tensor:
        """The references at t = 0: x_0 for "free" objects, 0 for "zero" ones."""
        if self.free.all():
            return x0.clone()
        return torch.where(torch.as_tensor(self.free), x0, torch.zeros_like(x0))

    def object_of(self, i: int) -> str:
        """The name of the object state i belongs to."""
        return next(o.name for o, sl in zip(self.objects, self.slices) if sl.start <= i < sl.stop)


def paper_objects(dt: float = 0.1, q: float = 1.0, q_goal: float = 1.0, r_goal: float = 1.0,
                  x0: tuple[np.ndarray, np.ndarray] | None = None, speed: float | None = None) -> tuple[Object, Object]:
    """The paper's scene ("LQR Parameter"): two planar double integrators, `vehicle` controlled and
    `autonomous` under the same LQR (Q = q_goal I, R = r_goal I), process noise q I, both tracking
    their free motion from x0 (default 0) or, with `speed`, from the origin at that speed in a random heading."""
    A, B = double_integrator(dt)
    x0 = x0 or (np.zeros(4), np.zeros(4))

    def vehicle(name: str, controlled: bool, start: np.ndarray) -> Object:
        return Object(name=name, controlled=controlled, A=A, B=B, Q=q_goal * np.eye(4), R=r_goal * np.eye(2),
                      W=q * np.eye(4), x0=np.asarray(start, dtype=float), x0_cov=np.zeros((4, 4)), reference="free",
                      dynamics="double-integrator", speed=speed)

    return vehicle("vehicle", True, x0[0]), vehicle("autonomous", False, x0[1])


def paper(dt: float = 0.1, q: float = 1.0, q_goal: float = 1.0, r_goal: float = 1.0) -> Plant:
    """The paper's plant: `paper_objects` joined."""
    return Plant(paper_objects(dt, q, q_goal, r_goal), dt)


def mv(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """M x for a batch of vectors x (..., n).

    A batched matrix-vector product, not `x @ M.T`: a 2-D GEMM's summation order
    depends on the batch size, and episode e must give the same bits whether it
    runs alone or in a batch of 1024 (uc codewords are raw float64).
    """
    return (M @ x.unsqueeze(-1)).squeeze(-1)


def lqr_control(x_hat: torch.Tensor, x_des: torch.Tensor, m: dict) -> torch.Tensor:
    """u = -K (x̂_ctl - x_des,ctl) over the controlled states.

    The paper writes u = -K x̂; tracking a moving reference needs the deviation.
    """
    c = m["ctl"]
    return -mv(m["K"], x_hat[..., c] - x_des[..., c])


def plant_step(
    x: torch.Tensor, x_des: torch.Tensor, u_ctl: torch.Tensor, v: torch.Tensor, m: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """One slot of the true plant: (x_{t+1}, x_des,t+1)."""
    x_next = mv(m["F"], x) + mv(m["G"], u_ctl) + mv(m["H"], x_des) + v
    return x_next, mv(m["A"], x_des)


def stage_cost(x: torch.Tensor, x_des: torch.Tensor, u: torch.Tensor, m: dict) -> torch.Tensor:
    """J_t = e_tᵀ Q_c e_t + u_tᵀ R_c u_t with e_t the TRUE deviation of the controlled states."""
    c = m["ctl"]
    e = x[..., c] - x_des[..., c]
    return (e * mv(m["Q_c"], e)).sum(-1) + (u * mv(m["R_c"], u)).sum(-1)
