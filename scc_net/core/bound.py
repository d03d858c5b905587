"""Steady-state rate-cost lower bound.

What no codec can beat: the least long-run LQG cost at R bits per slot (over all
sensors together), after Tanaka, Kim, Parrilo and Mitter, "Semidefinite programming
approach to Gaussian sequential rate-distortion trade-offs", IEEE TAC 2017, and
Tanaka, Esfahani and Mitter, "LQG control with minimum directed information:
semidefinite programming approach", IEEE TAC 2018.

**Construction.** Put every sensor's observation at one encoder (stack the C^s,
W = blkdiag(σ_s² I)); distributed encoders can only do worse, so this is a valid
lower bound for them. That encoder can run the full steady-state Kalman filter on
the model of `scc_net.core.plant` (x' = F x + G u + H x_des + v, v ~ N(0, Q)), with

    P⁻ = DARE(F, C, Q, W),  Sᵢ = C P⁻ Cᵀ + W,  L = P⁻ Cᵀ Sᵢ⁻¹,  P = P⁻ − L C P⁻.

The cost splits as J = tr(S Q_ctl) + tr(Θ P_ctl) + tr(Θ E[(x̂ − x̌)(x̂ − x̌)ᵀ]_ctl) with
x̂ the filter's estimate, x̌ the controller's, Θ = Kᵀ(R_c + B_cᵀ S B_c)K; the first
two terms are the uncompressed cost J_uc. The controlled objects' block of x̂ is a
fully observed Gauss–Markov process,

    x̂_ctl,t+1 = A_c x̂_ctl,t + B_c u_t + w̃_t,   w̃ ~ N(0, W̃),  W̃ = (L Sᵢ Lᵀ)_ctl = (P⁻ − P)_ctl,

and the least tr(Θ P) (P: the error covariance of the controller's estimate of
x̂_ctl, a posteriori) at directed information R bits per slot is the SDP

    min tr(Θ P)  s.t.  ½ (log det W̃ − log det Π) / ln 2 ≤ R,  Π ≻ 0,
                       P ⪯ A_c P A_cᵀ + W̃,  [[P − Π, P A_cᵀ], [A_c P, A_c P A_cᵀ + W̃]] ⪰ 0,

so J_lb(R) = J_uc + that minimum. Directed information lower-bounds the expected
length of any causal code, fixed- or variable-length. The SDP is solved in
coordinates where W̃ = I (x ↦ W̃^{-1/2} x; the raw problem is badly conditioned),
with cvxpy and Clarabel (log det is exponential-cone representable). J_lb(R) is
non-increasing in R and tends to J_uc as R → ∞. It is finite only above the data-rate
theorem's minimum Σ log₂|λ_i| over A_c's eigenvalues with |λ_i| ≥ 1 (`min_rate_bits`); the
paper's A_c has all its eigenvalues at 1, so there every R > 0 is feasible and J_lb → ∞ as R → 0.

**Noise regimes.** scc-net's sensor noise switches (a Markov chain or a schedule).
The bound is computed for fixed regimes, and they bound the switching system
differently:

- ``good`` (σ² = noise.good at every sensor): a *valid lower bound* on the long-run
  cost of the switching system at rate R. The switching system's sensors are the
  all-good ones plus extra independent noise, which an encoder of the all-good
  system could add itself, so nothing achievable there beats the all-good optimum.
- ``bad`` (σ² = noise.bad everywhere): *not* a lower bound for the switching
  system, only the bound of its worst regime (the switching system can do better).
- ``seg1``… (schedule scenarios, one per segment's good/bad pattern): the bound if
  that segment's noise held for ever; between ``good`` and ``bad``, and not a bound
  on the schedule as a whole.

All numbers are long-run (steady-state) averages; a finite run that starts from a
nearly known state (sigma0 = 1e-4) has a short transient below the steady state.
"""
from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg as sla

from scc_net.core.plant import Plant
from scc_net.core.scenario import Scenario

DEFAULT_RATES = (0.5, 1, 2, 3, 4, 6, 9, 12, 18)
LN2 = math.log(2.0)

REGIME_MEANING = {
    "good": "valid lower bound on the switching system's long-run cost",
    "bad": "NOT a lower bound for the switching system: the bound of its worst regime",
    "seg": "the bound if this segment's noise held for ever; between good and bad, not a bound on the schedule",
}


# ---------------------------------------------------------------- regimes and the steady-state filter


def regimes(scn: Scenario) -> dict[str, tuple[float, ...]]:
    """Regime name -> σ² per sensor: good, bad and, for a schedule, seg1, seg2, … (one per segment)."""
    S, nz = scn.S, scn.noise
    out = {"good": (nz.good,) * S, "bad": (nz.bad,) * S}
    if nz.model == "schedule":
        for j, (_, bad) in enumerate(nz.segments, 1):
            out[f"seg{j}"] = tuple(nz.bad if b else nz.good for b in bad)
    return out


def _meaning(name: str) -> str:
    return REGIME_MEANING.get(name, REGIME_MEANING["seg"] if name.startswith("seg") else "given noise")


def _resolve(src: Any, regime: Any) -> tuple[Plant, np.ndarray, np.ndarray, str, list[float] | None]:
    """(plant, stacked C, W, regime name, σ² per sensor or None) from a Scenario or (plant, C, W)."""
    if isinstance(src, Scenario):
        table = regimes(src)
        if isinstance(regime, str):
            if regime not in table:
                raise ValueError(f"regime {regime!r}: expected one of {', '.join(table)}")
            name, s2 = regime, table[regime]
        else:
            s2 = tuple(float(v) for v in regime)
            if len(s2) != src.S:
                raise ValueError(f"regime: expected {src.S} noise variances (one per sensor), got {len(s2)}")
            name = "custom"
        C = np.vstack([s.C for s in src.sensors])
        W = sla.block_diag(*[v * np.eye(s.n_y) for v, s in zip(s2, src.sensors)])
        return src.plant(), C, W, name, list(s2)
    if not (isinstance(src, (tuple, list)) and len(src) == 3):
        raise TypeError("steady_state: expected a Scenario or a tuple (plant, C, W)")
    plant, C, W = src
    Cs = [np.atleast_2d(np.asarray(c, dtype=float)) for c in (C if isinstance(C, (list, tuple)) else [C])]
    if any(c.shape[1] != plant.n_x for c in Cs):
        raise ValueError(f"C: expected {plant.n_x} columns (y = C x)")
    Cst = np.vstack(Cs)
    Wa = np.asarray(W, dtype=float)
    s2 = None
    if Wa.ndim == 0:
        s2 = [float(Wa)] * len(Cs)
        Wm = float(Wa) * np.eye(Cst.shape[0])
    elif Wa.ndim == 1 and len(Wa) == len(Cs):  # σ² per sensor
        s2 = [float(v) for v in Wa]
        Wm = sla.block_diag(*[v * np.eye(c.shape[0]) for v, c in zip(Wa, Cs)])
    elif Wa.shape == (Cst.shape[0], Cst.shape[0]):
        Wm = Wa
    else:
        raise ValueError(f"W: expected σ², one σ² per sensor, or a {Cst.shape[0]}x{Cst.shape[0]} matrix")
    return plant, Cst, Wm, "given", s2


def steady_state(src: Any, regime: Any = "good") -> dict:
    """Steady-state fusion Kalman filter with every observation at one place.

    `src` is a Scenario (then `regime` is a name from `regimes(src)` or σ² per sensor)
    or a tuple (plant, C, W): C one (n_y, n_x) matrix or a list of them, W a σ², σ² per
    sensor or the full noise covariance (`regime` is then ignored). Returns J_uc =
    tr(S Q_ctl) + tr(Θ P_ctl) and W_tilde = (L Sᵢ Lᵀ)_ctl, plus the filter's matrices
    (P_pred, P, L, S_innov) and what `lower_bound` needs (A_ctl, theta).
    """
    plant, C, W, name, s2 = _resolve(src, regime)
    try:
        P_pred = sla.solve_discrete_are(plant.F.T, C.T, plant.Q, W)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise ValueError(f"no steady-state Kalman filter for regime {name!r} (is (F, C) detectable?): {e}") from None
    S_innov = C @ P_pred @ C.T + W
    L = np.linalg.solve(S_innov, C @ P_pred).T  # P⁻ Cᵀ Sᵢ⁻¹ (Sᵢ, P⁻ symmetric)
    P = P_pred - L @ C @ P_pred
    P = 0.5 * (P + P.T)
    c = np.ix_(plant.ctl, plant.ctl)
    W_tilde = (L @ S_innov @ L.T)[c]
    J_process = float(np.trace(plant.S @ plant.Q[c]))  # tr(S Q_ctl): the controlled objects' process noise
    J_est = float(np.trace(plant.theta @ P[c]))
    return {
        "regime": name, "sigma2": s2, "J_uc": J_process + J_est, "J_process": J_process, "J_estimation": J_est,
        "W_tilde": 0.5 * (W_tilde + W_tilde.T), "P_pred": P_pred, "P": P, "L": L, "S_innov": S_innov,
        "A_ctl": plant.A_c, "theta": plant.theta, "F": plant.F, "C": C,
    }


# ---------------------------------------------------------------- the SDP


def _whiten(A: np.ndarray, W: np.ndarray, Theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(W^{-1/2} A W^{1/2}, W^{1/2} Θ W^{1/2}, log det W): the problem in coordinates where W = I."""
    A, W, Theta = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, W, Theta))
    w, V = np.linalg.eigh(0.5 * (W + W.T))
    if w.min() <= 1e-10 * max(w.max(), 1e-300):
        raise ValueError(f"W_tilde is singular (eigenvalues {w}): the bound needs a full-rank update noise")
    Wh, Wih = (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T
    T = Wh @ Theta @ Wh
    return Wih @ A @ Wh, 0.5 * (T + T.T), float(np.sum(np.log(w)))


def _lmis(cp: Any, A1: np.ndarray, P: Any, Pi: Any) -> list:
    n = A1.shape[0]
    M = A1 @ P @ A1.T + np.eye(n)
    Z = cp.bmat([[P - Pi, P @ A1.T], [A1 @ P, M]])
    return [M - P >> 0, 0.5 * (Z + Z.T) >> 0]


def _solve(prob: Any, what: str = "") -> float | None:
    """Objective value; None where the solver finds the problem infeasible."""
    import cvxpy as cp

    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as e:
        raise RuntimeError(f"rate-cost SDP{what}: the solver failed (a rate very near the minimum "
                           f"gives a huge, ill-conditioned cost): {e}") from None
    if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return None
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise RuntimeError(f"rate-cost SDP{what}: solver status {prob.status}")
    return float(prob.value)


def min_stabilizing_rate(A: np.ndarray) -> tuple[float, bool]:
    """(Σ log₂|λ| over the eigenvalues of A with |λ| ≥ 1, whether there is any): below that rate, and at it
    when there is such an eigenvalue, no code keeps the cost finite (data-rate theorem)."""
    lam = np.abs(np.linalg.eigvals(np.atleast_2d(A)))
    big = lam >= 1.0 - 1e-9
    return float(np.sum(np.log2(np.maximum(lam[big], 1.0)))), bool(big.any())


def rate_cost(A: np.ndarray, W: np.ndarray, Theta: np.ndarray, rates: Sequence[float]) -> list[float]:
    """min tr(Θ P) at directed information ≤ R bits per slot, for each R (inf where infeasible).

    For a fully observed x' = A x + B u + w, w ~ N(0, W) (W ≻ 0). The problem is
    built once, with R as a parameter, and solved per rate.
    """
    import cvxpy as cp

    A1, T1, _ = _whiten(A, W, Theta)
    r_min, marginal = min_stabilizing_rate(A)  # the raw A: whitening blurs A_c's Jordan blocks
    n = A1.shape[0]
    P, Pi = cp.Variable((n, n), symmetric=True), cp.Variable((n, n), symmetric=True)
    R = cp.Parameter(nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.trace(T1 @ P)), _lmis(cp, A1, P, Pi) + [-0.5 * cp.log_det(Pi) <= R * LN2])
    out = []
    for r in rates:
        r = float(r)
        if not r >= 0 or math.isinf(r):
            raise ValueError(f"rate {r!r}: expected a finite number of bits per slot >= 0")
        if r < r_min or (r == r_min and marginal):  # below the data-rate theorem's minimum: no finite cost
            out.append(math.inf)
            continue
        R.value = r
        v = _solve(prob, f" at R = {r:g} bits per slot")
        out.append(math.inf if v is None else max(v, 0.0))
    return out


def optimal_sensor(A: np.ndarray, W: np.ndarray, Theta: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """The SDP's optimum at `rate` bits per slot, in the original coordinates: (P, P_prior), the steady-state
    posterior and prior (A P Aᵀ + W) error covariances of the optimal virtual sensor (Tanaka et al. 2017).
    Its measurement directions are the eigenvectors of P_prior^{-1/2} P P_prior^{-1/2} below 1."""
    import cvxpy as cp

    A1, T1, _ = _whiten(A, W, Theta)
    n = A1.shape[0]
    P, Pi = cp.Variable((n, n), symmetric=True), cp.Variable((n, n), symmetric=True)
    prob = cp.Problem(cp.Minimize(cp.trace(T1 @ P)), _lmis(cp, A1, P, Pi) + [-0.5 * cp.log_det(Pi) <= rate * LN2])
    if _solve(prob, f" at R = {rate:g} bits per slot") is None:
        raise ValueError(f"rate {rate:g}: infeasible (below the data-rate minimum)")
    w, V = np.linalg.eigh(0.5 * (W + W.T))
    Wh = (V * np.sqrt(w)) @ V.T
    P0 = Wh @ (0.5 * (P.value + P.value.T)) @ Wh
    return P0, A @ P0 @ A.T + W


def scalar_rate_closed_form(a: float, sigma2: float, theta: float, D: float) -> float:
    """R(D) = max(0, ½ log₂(a² + σ²θ/D)) for x' = a x + u + w, w ~ N(0, σ²), cost θ·E(x − x̌)²."""
    return max(0.0, 0.5 * math.log2(a * a + sigma2 * theta / D))


def _steady(src: Any, regime: Any) -> dict:
    """`src` itself if it is a `steady_state` result, else its steady state in `regime`."""
    return src if isinstance(src, dict) and "W_tilde" in src else steady_state(src, regime)


def lower_bound(src: Any, rates: Sequence[float], regime: Any = "good") -> list[float]:
    """J_lb(R) = J_uc + min tr(Θ P) for each rate R (bits per slot over all sensors); inf if infeasible.

    `src`: a Scenario, a tuple (plant, C, W) (see `steady_state`) or a `steady_state` result.
    """
    ss = _steady(src, regime)
    return [ss["J_uc"] + v for v in rate_cost(ss["A_ctl"], ss["W_tilde"], ss["theta"], rates)]


# ---------------------------------------------------------------- the other levels: L2 (est_mse), L1 (rec_mse)


def estimation_bound(src: Any, rates: Sequence[float], regime: Any = "good") -> tuple[float, list[float]]:
    """L2's limit: (tr P / n_x, the least est_mse E‖x − x̂‖²/n_x at R bits per slot, for each R).

    The construction above with the whole state in place of the controlled objects' block: the
    fusion's error is the full filter's (tr P) plus its distance to the filter's estimate, whose process
    x̂_t+1 = F x̂_t + … + w̃ has w̃ ~ N(0, P⁻ − P); the SDP with Θ = I/n_x gives the least of the latter.
    In the good regime a valid lower bound for the switching system, by the same argument as J_lb."""
    ss = _steady(src, regime)
    W = ss["P_pred"] - ss["P"]
    n = ss["F"].shape[0]
    base = float(np.trace(ss["P"])) / n
    return base, [base + v for v in rate_cost(ss["F"], 0.5 * (W + W.T), np.eye(n) / n, rates)]


def water_filling(lam: np.ndarray, R: float) -> float:
    """Σ_i min(θ, λ_i) with Σ_i max(0, ½ log₂(λ_i / θ)) = R: the least E‖e − ê‖² of e ~ N(0, diag λ) that
    any description of R bits allows (reverse water-filling, Cover & Thomas 10.3.3)."""
    lam = np.sort(np.asarray(lam, dtype=float))[::-1]
    if R <= 0:
        return float(lam.sum())
    for k in range(1, len(lam) + 1):  # the k largest get bits: θ = (Π λ_1..k)^(1/k) 2^(−2R/k)
        theta = float(np.exp(np.mean(np.log(lam[:k])) - 2 * R * LN2 / k))
        if theta <= lam[k - 1] and (k == len(lam) or theta > lam[k]):
            return float(k * theta + lam[k:].sum())
    raise AssertionError("water_filling: no water level")  # unreachable: k = n always qualifies


def regime_mix(scn: Scenario) -> list[tuple[float, tuple[float, ...]]]:
    """(long-run fraction of slots, σ² per sensor) of each noise configuration: every sensor's Markov chain
    is at its stationary law (1/2, 1/2) from slot 0 on (`rng.noise_states`) and the chains are independent;
    a schedule spends its segments' shares of slots."""
    nz = scn.noise
    if nz.model == "schedule":
        total = sum(n for n, _ in nz.segments)
        return [(n / total, tuple(nz.bad if b else nz.good for b in bad)) for n, bad in nz.segments]
    S = scn.S
    return [(0.5**S, tuple(nz.bad if (k >> s) & 1 else nz.good for s in range(S))) for k in range(2**S)]


def reconstruction_bound(scn: Scenario, rates: Sequence[float]) -> list[float]:
    """L1's limit: the least long-run rec_mse (E‖y − ŷ‖² over every sensor's elements) at R bits per slot.

    Give the decoder every past observation of every sensor for free: y_t is then N(C x̂⁻_t, C P⁻_t Cᵀ + W_t)
    and R bits describe it no better than reverse water-filling on that covariance's eigenvalues. P⁻_t is
    at least the all-good steady state P⁻ (more noise never shrinks it), so a slot with noise W costs at
    least `water_filling`(eig(C P⁻ Cᵀ + W), R); averaged over the noise configurations (`regime_mix`).
    Valid for any code, distributed or not; a slot that sends nothing costs at least what R = 0 gives."""
    ss = steady_state(scn, "good")
    C, n = ss["C"], ss["C"].shape[0]
    CPC = C @ ss["P_pred"] @ C.T
    eigs = [(frac, np.linalg.eigvalsh(CPC + _resolve(scn, s2)[2])) for frac, s2 in regime_mix(scn)]
    return [sum(frac * water_filling(lam, float(R)) for frac, lam in eigs) / n for R in rates]


def bits_to_bound(J: float, J_uc_sim: float, bound_R: np.ndarray, bound_excess: np.ndarray,
                  R: float) -> tuple[float | None, bool]:
    """How many more bits than the bound a scheme needs for its cost: R − R_lb, where the bound's excess
    over its own J_uc, J_lb(R_lb) − J_uc, equals the scheme's paired excess over uc; and whether that is
    only a lower limit (the bound reaches the excess below the grid's least rate). None: indistinguishable
    from uncompressed (excess at or below the bound's at the grid's top rate)."""
    ex = J - J_uc_sim
    if ex <= bound_excess[-1]:
        return None, False
    if ex >= bound_excess[0]:
        return float(R - bound_R[0]), True
    R_lb = float(np.interp(-ex, -bound_excess, bound_R))  # excess falls with R
    return float(R - R_lb), False


BOUNDED = {  # level -> (what it bounds, the name of its R = ∞ column)
    "L3": ("J_lb(R), the LQR cost", "J_uc"),
    "L2": ("the estimation error est_mse = E‖x − x̂‖²/n_x", "tr(P)/n_x"),
    "L1": ("the reconstruction error rec_mse = E‖y − ŷ‖²/N_y", "R=0"),
}


def format_bits_to_bound(row: dict, key: str = "bits_to_bound", nd: int = 1) -> str:
    """A row's `bits_to_bound` result as a table cell: '-' (not rated), '≈ 0' (as good as uncompressed), '> x'
    (only a lower limit: beyond the grid)."""
    if key not in row:
        return "-"
    v = row[key]
    return "≈ 0" if v is None else (f"> {v:.{nd}f}" if row[f"{key}_at_least"] else f"{v:.{nd}f}")


def bound_table(scn: Scenario, rates: Sequence[float] = DEFAULT_RATES, level: str = "L3") -> dict:
    """The level's bound at each rate: per noise regime (see `regimes`) with what each one bounds for L3 and
    L2; L1's one long-run row over the regime mix (`reconstruction_bound`), a valid lower bound."""
    if level not in BOUNDED:
        raise ValueError(f"level {level!r}: expected one of {', '.join(BOUNDED)}")
    t0 = time.perf_counter()
    rows = []
    if level == "L1":
        lb = reconstruction_bound(scn, [0.0, *rates])
        rows.append({"regime": "long-run", "sigma2": [scn.noise.good, scn.noise.bad], "J_uc": lb[0], "J_lb": lb[1:],
                     "meaning": "valid lower bound on the switching system's long-run rec_mse (every regime mix)"})
    for name in regimes(scn) if level != "L1" else ():
        ss = steady_state(scn, name)
        uc, lb = (ss["J_uc"], lower_bound(ss, rates)) if level == "L3" else estimation_bound(ss, rates)
        meaning = _meaning(name) if level == "L3" else _meaning(name).replace("cost", "est_mse")
        rows.append({"regime": name, "sigma2": ss["sigma2"], "J_uc": uc, "J_lb": lb, "meaning": meaning})
    return {"scenario": scn.name, "sensors": scn.S, "level": level, "rates": [float(r) for r in rates], "regimes": rows,
            "min_rate_bits": min_rate_bits(scn), "solve_s": time.perf_counter() - t0}


def min_rate_bits(scn: Scenario) -> float:
    """The data-rate theorem's minimum for the scene: Σ log₂|λ_i| over the controlled objects' eigenvalues
    with |λ_i| >= 1, bits per slot over all sensors. Below it no code keeps the loop's cost bounded (Nair and
    Evans 2004; Tatikonda and Mitter 2004); 0 for the paper's marginally stable double integrators."""
    return min_stabilizing_rate(scn.plant().A_c)[0]
