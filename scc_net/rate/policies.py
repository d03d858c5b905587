"""The built-in rate policies (equal, greedy) and the budget guard; the interface is `scc_net.core.policy`."""
from __future__ import annotations

import numpy as np
import torch

from scc_net.core.kalman import cholesky, inverse, kf_predict
from scc_net.core.plant import lqr_control, mv
from scc_net.core.policy import Fixed, PolicyObs, RatePolicy
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.rate import registry

# β per level, the weight of the drift term V_t Σ_s R_t^s against the level's loss (paper).
BETA = {"L1": 0.05, "L2": 0.01, "L3": 0.03}


class Equal(RatePolicy):
    """`equal`: budget R bits per slot split evenly across sensors.

    Where R/S is not a whole number of latent elements, each sensor time-shares
    with an error-diffusion counter (staggered across sensors), so the long-term
    average meets R exactly whenever R T / (S N_z) is whole, else to within one
    element per sensor over the episode.
    """

    def __init__(self, budget: float | torch.Tensor, n_z: list[int]):
        R = torch.as_tensor(budget, dtype=torch.float64)  # one R, or one per episode of the batch
        self.e = R.unsqueeze(-1) / len(n_z) / torch.tensor(n_z, dtype=torch.float64)  # (S,) or (B, S)
        if (R < 0).any() or (self.e > MAX_BITS).any():
            limit = len(n_z) * min(n_z) * MAX_BITS
            raise ValueError(f"budget: expected 0..{limit} bits per slot for equal allocation, got {budget}")
        self.offset = torch.arange(len(n_z), dtype=torch.float64) / len(n_z)

    def init_state(self, batch):
        return self.offset.expand(batch, -1).clone()

    def act(self, obs, acc):
        return diffuse(acc, self.e)


def diffuse(acc: torch.Tensor, rate: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Error diffusion: whole bits per element this slot so that their running sum tracks Σ rate."""
    nxt = acc + rate
    return (torch.floor(nxt + 1e-9) - torch.floor(acc + 1e-9)).to(torch.int64), nxt


class BudgetGuard:
    """Hard long-term budget: no grant may push V_t+1 above a slack of `slack`·R·T bits.

    Since the episode's average is R + V_T/T, this keeps it within R·(1 + slack)
    whatever the policy proposes. It trims the largest grants first.
    """

    SLACK = 0.01

    @staticmethod
    def allowed(V: torch.Tensor, budget: torch.Tensor | float, horizon: int, slack: float = SLACK) -> torch.Tensor:
        """Bits this slot may spend, (B,): what keeps V_t+1 <= slack·R·T."""
        R = torch.as_tensor(budget, dtype=torch.float64)
        return slack * R * horizon + R - V

    @staticmethod
    def cap(r: torch.Tensor, V: torch.Tensor, budget: torch.Tensor | float, horizon: int,
            n_z: torch.Tensor, slack: float = SLACK) -> torch.Tensor:
        allowed = BudgetGuard.allowed(V, budget, horizon, slack)
        r = r.clone()
        for _ in range(r.shape[-1] * MAX_BITS):
            spent = (r * n_z).sum(-1)
            over = (spent > allowed + 1e-9) & (spent > 0)  # an overdrawn queue leaves everyone silent
            if not over.any():
                break
            s = (r * n_z).argmax(-1)
            r[over, s[over]] -= 1
        return r


class Greedy(RatePolicy):
    """`greedy-l<l>`: drift-plus-penalty with a Kalman model, no learning.

    Each slot it adds N_z bits at a time where the model predicts the largest drop in
    the level's loss per bit, while that drop exceeds the penalty β V_t per bit and
    the budget guard allows. The model is the DPCM one: r bits on sensor s convey its
    whitened innovation along the best N_z directions with the Gaussian quantizer's
    relative error δ_r, i.e. Fisher information Hᵀ(I − M + δ_r I)⁻¹H about x; a code with a
    model of its own (`Codec.rate_information`: dpcm-alloc) is scored by that instead (L2, L3).
    Losses: L1 Σ_s E‖y − ŷ‖²/n_y / S (ŷ = 0 when silent), L2 tr Σ_t|t / n_x,
    L3 tr(Θ Σ_t|t,ctl) (the LQR cost's share of the estimation error).
    `lookahead` (L2, L3) scores the mean of this slot's loss and the next slot's, were the
    same grants made again: the myopic loss never pays for refining a state that matters
    only through what it does to later updates.
    """

    def __init__(self, level: str, scn: Scenario, budget: float | torch.Tensor, beta: float, horizon: int,
                 lookahead: bool = False, codecs: list | None = None):
        from scc_net.core.quantize import gauss_tables

        # budget: one R, or one per episode of the batch (the rate environment draws R per episode)
        self.level, self.budget, self.beta, self.T = level, torch.as_tensor(budget, dtype=torch.float64), beta, horizon
        self.lookahead = lookahead and level != "L1"
        self.codecs = codecs  # a code with its own `rate_information` (dpcm-alloc) is scored by it (L2, L3)
        plant = scn.plant()
        self.m = plant.t
        self.C = [torch.as_tensor(s.C, dtype=torch.float64) for s in scn.sensors]
        self.n_z = torch.tensor([s.n_z for s in scn.sensors])
        self.good, self.bad = scn.noise.good, scn.noise.bad
        self.delta = gauss_tables(MAX_BITS)[1]  # δ_r, relative MSE of the r-bit Gaussian quantizer
        n = plant.n_x
        omega = np.eye(n) / n if level == "L2" else np.zeros((n, n))
        if level == "L3":
            omega = plant.theta_x.copy()
        self.omega = torch.as_tensor(omega)
        try:
            self.A_inv = torch.linalg.inv(self.m["A"])
        except torch.linalg.LinAlgError:  # a singular A (a deadbeat object): the references' last step, in least squares
            self.A_inv = torch.linalg.pinv(self.m["A"])
        # Directions: the level's weight plus a little MSE, as the DPCM codec picks them.
        self.weight = self.omega / max(float(torch.trace(self.omega)), 1e-12) + 0.1 * torch.eye(n, dtype=torch.float64) / n

    def _prior(self, obs: PolicyObs) -> tuple[torch.Tensor, torch.Tensor]:
        if obs.t == 0:
            return obs.x_post, obs.P_post
        x_des_prev = mv(self.A_inv, obs.x_des)
        u = lqr_control(obs.x_post, x_des_prev, self.m)
        return kf_predict(obs.x_post, obs.P_post, u, x_des_prev, self.m)

    def _sensor_model(self, s: int, w: torch.Tensor, x: torch.Tensor, P: torch.Tensor):
        """(H (B, n_z, n_x), M (B, n_z, n_z), E‖y‖² = ‖C x̂⁻‖² + tr S, tr S, top-n_z eigenvalues of S summed)."""
        C = self.C[s]
        S_cov = C @ P @ C.T + torch.diag_embed(w.unsqueeze(-1).expand(-1, C.shape[0]))
        L = cholesky(S_cov)
        G = torch.linalg.solve_triangular(L, C @ P, upper=False)  # whitened innovation vs state error
        _, U = torch.linalg.eigh(G @ self.weight @ G.transpose(-1, -2))
        D = U[:, :, -int(self.n_z[s]):]
        H = D.transpose(-1, -2) @ torch.linalg.solve_triangular(L, C.expand(L.shape[0], -1, -1), upper=False)
        M = H @ P @ H.transpose(-1, -2)
        lam = torch.linalg.eigvalsh(S_cov)[:, -int(self.n_z[s]):].sum(-1)
        tr_S = torch.diagonal(S_cov, dim1=-2, dim2=-1).sum(-1)
        return H, M, (mv(C, x) ** 2).sum(-1) + tr_S, tr_S, lam

    def _loss(self, r: torch.Tensor, info0: torch.Tensor, models) -> torch.Tensor:
        if self.level == "L1":  # the innovation's top directions, quantized: tr S − (1 − δ_r) Σλ
            rec = [torch.where(r[:, s] > 0, tr_S - (1 - self.delta[r[:, s]]) * lam, silent) / self.C[s].shape[0]
                   for s, (_, _, silent, tr_S, lam) in enumerate(models)]
            return torch.stack(rec, -1).mean(-1)
        J = sum(J[r[:, s], torch.arange(r.shape[0])] for s, J in enumerate(models))
        P = inverse(info0 + J)
        loss = (self.omega * P).sum((-1, -2))
        if not self.lookahead:
            return loss
        # One slot ahead, the same grants again: what these bits are worth to the next slot's update too
        # (information about a vehicle that sensors mix with the controlled one pays off there).
        P_next = inverse(inverse(self.m["F"] @ P @ self.m["F"].T + self.m["Q"]) + J)
        return 0.5 * (loss + (self.omega * P_next).sum((-1, -2)))

    def _information(self, H: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
        """(MAX_BITS + 1, B, n_x, n_x): the Fisher information about x of r = 0..6 bits on one sensor."""
        eye = torch.eye(H.shape[1], dtype=H.dtype)
        J = [torch.zeros(H.shape[0], H.shape[-1], H.shape[-1], dtype=H.dtype)]
        J += [H.transpose(-1, -2) @ torch.linalg.solve(eye - M + self.delta[r] * eye, H) for r in range(1, MAX_BITS + 1)]
        return torch.stack(J)

    def _code_information(self, s: int, w: torch.Tensor, x: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        """What r = 0..6 bits on sensor s are worth: its code's own model where it has one, else dpcm's."""
        J = self.codecs[s].rate_information(w.unsqueeze(-1).expand(-1, self.C[s].shape[0]), P) if self.codecs else None
        return self._information(*self._sensor_model(s, w, x, P)[:2]) if J is None else J

    def act(self, obs, state):
        x, P = self._prior(obs)
        w = torch.where(obs.bad, torch.tensor(self.bad, dtype=torch.float64), torch.tensor(self.good, dtype=torch.float64))
        model = self._sensor_model if self.level == "L1" else self._code_information
        models = [model(s, w[:, s], x, P) for s in range(len(self.C))]
        info0 = inverse(P)
        B, S = obs.V.shape[0], len(self.C)
        r = torch.zeros(B, S, dtype=torch.int64)
        allowed = BudgetGuard.allowed(obs.V, self.budget, self.T)
        loss = self._loss(r, info0, models)
        active = torch.ones(B, dtype=torch.bool)
        for _ in range(S * MAX_BITS):
            gains, trials = [], []
            for s in range(S):
                trial = r.clone()
                trial[:, s] = (trial[:, s] + 1).clamp(max=MAX_BITS)
                new = self._loss(trial, info0, models)
                per_bit = (loss - new) / self.n_z[s]
                ok = (r[:, s] < MAX_BITS) & ((trial * self.n_z).sum(-1) <= allowed + 1e-9)
                gains.append(torch.where(ok, per_bit, torch.full_like(per_bit, -torch.inf)))
                trials.append(new)
            gain = torch.stack(gains, -1)
            best = gain.argmax(-1)
            # A bit must buy something, even when V_t < 0 makes spending look free (L3: sensors that
            # see only the autonomous vehicle).
            top = gain.max(-1).values
            take = active & (top > self.beta * obs.V) & (top > 0)
            if not take.any():
                break
            idx = torch.nonzero(take).squeeze(-1)
            r[idx, best[idx]] += 1
            loss = torch.where(take, torch.stack(trials, -1).gather(-1, best[:, None]).squeeze(-1), loss)
            active = take
        return r, state


def make_teacher(name: str, level: str, scn: Scenario, budget: float | torch.Tensor, horizon: int,
                 codecs: list | None = None) -> RatePolicy:
    """The level's greedy allocator, or equal allocation: what a cloned agent copies and sees as its proposal."""
    if name == "greedy":
        return Greedy(level, scn, budget, BETA[level], horizon, codecs=codecs)
    if name == "equal":
        return Equal(budget, [s.n_z for s in scn.sensors])
    raise ValueError(f"teacher: expected one of {', '.join(registry.TEACHERS)}, got {name!r}")


def make_policy(name: str, scn: Scenario, rate: int | None, budget: float | None,
                horizon: int | None = None, codecs: list | None = None) -> RatePolicy:
    """A built-in policy (`registry.POLICIES`); trained agents and users' classes load through
    `assemble.resolve_policy`. greedy scores bits with the codecs' own model where they have one
    (`Codec.rate_information`)."""
    if registry.kind(name) != "built-in":
        raise ValueError(f"policy {name}: not a built-in one ({', '.join(registry.POLICIES)}); trained agents and "
                         "users' classes load through scc_net.rate.assemble.resolve_policy")
    n_z = [s.n_z for s in scn.sensors]
    if name == "fixed":
        if rate is None:
            raise ValueError("policy fixed: needs --rate r (bits per element)")
        return Fixed(rate, len(n_z))
    if budget is None:
        raise ValueError(f"policy {name}: needs --budget R (bits per slot, all sensors)")
    if name == "equal":
        return Equal(budget, n_z)
    level = registry.GREEDY[name]
    return Greedy(level, scn, budget, BETA[level], horizon or scn.slots, codecs=codecs)
