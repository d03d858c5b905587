"""Steady-state rate-cost lower bound (scc_net.core.bound)."""
from __future__ import annotations

import argparse
import itertools
import json
import math

import numpy as np
import pytest

from scc_net.cli import bound as cli_bound
from scc_net.core import bound
from scc_net.core import plant as plant_mod
from scc_net.core import scenario

C8 = np.random.default_rng(0).uniform(-0.2, 0.2, (8, 8))


# Two other routes to the scalar rate-distortion function, to check `bound`'s against.
def min_rate(A: np.ndarray, W: np.ndarray, Theta: np.ndarray, D: float) -> float:
    """The dual form: least directed information (bits per slot) with tr(Θ P) ≤ D (inf if infeasible)."""
    import cvxpy as cp

    A1, T1, _ = bound._whiten(A, W, Theta)
    n = A1.shape[0]
    P, Pi = cp.Variable((n, n), symmetric=True), cp.Variable((n, n), symmetric=True)
    prob = cp.Problem(cp.Minimize(-0.5 * cp.log_det(Pi) / bound.LN2), bound._lmis(cp, A1, P, Pi) + [cp.trace(T1 @ P) <= D])
    v = bound._solve(prob, f" at D = {D:g}")
    return math.inf if v is None else max(v, 0.0)


def scalar_rate_sdp(a: float, sigma2: float, theta: float, D: float) -> float:
    """The scalar SDP built directly (no whitening): min ½ log₂(σ²/π) s.t. θp ≤ D, p ≤ a²p + σ²,
    [[p − π, ap], [ap, a²p + σ²]] ⪰ 0. Its closed form is `scalar_rate_closed_form`."""
    import cvxpy as cp

    p, pi = cp.Variable(), cp.Variable()
    M = cp.reshape(cp.hstack([p - pi, a * p, a * p, a * a * p + sigma2]), (2, 2), order="C")
    cons = [p <= a * a * p + sigma2, M >> 0, theta * p <= D]
    prob = cp.Problem(cp.Minimize(0.5 * (math.log(sigma2) - cp.log(pi)) / bound.LN2), cons)
    v = bound._solve(prob)
    return math.inf if v is None else max(v, 0.0)


@pytest.fixture(scope="module")
def ss1():
    return bound.steady_state((plant_mod.paper(), C8, 1.0))


@pytest.fixture(scope="module")
def ss30():
    return bound.steady_state((plant_mod.paper(), C8, 30.0))


def test_expected_numbers(ss1, ss30):
    """The issue's numbers (spec: 0.5 %; these match to 1e-4)."""
    assert ss1["J_uc"] == pytest.approx(129.61, rel=1e-4)
    assert ss30["J_uc"] == pytest.approx(405.16, rel=1e-4)
    assert bound.lower_bound(ss1, [1, 3]) == pytest.approx([142.75, 131.36], rel=1e-4)
    assert bound.lower_bound(ss30, [3]) == pytest.approx([409.00], rel=1e-4)


def test_w_tilde_is_the_filter_update(ss1):
    """W̃ = (L Sᵢ Lᵀ)_ctl = (P⁻ − P)_ctl, symmetric positive definite."""
    W = ss1["W_tilde"]
    assert np.allclose(W, (ss1["P_pred"] - ss1["P"])[:4, :4], atol=1e-9)
    assert np.allclose(W, W.T) and np.linalg.eigvalsh(W).min() > 0


@pytest.mark.parametrize("D", [0.2, 0.5, 1.0, 2.0, 5.0, 20.0])
def test_scalar_closed_form(D):
    """R(D) = ½ log₂(a² + σ²θ/D) for a = 1.2, σ² = 1, θ = 2: the scalar SDP built directly and the general one."""
    a, s2, th = 1.2, 1.0, 2.0
    R = bound.scalar_rate_closed_form(a, s2, th, D)
    assert scalar_rate_sdp(a, s2, th, D) == pytest.approx(R, rel=1e-6, abs=1e-7)
    assert min_rate(a, s2, th, D) == pytest.approx(R, rel=1e-6, abs=1e-7)
    # the inverse, through the whitened rate_cost: D(R) = σ²θ / (4^R − a²)
    assert bound.rate_cost(a, s2, th, [R])[0] == pytest.approx(D, rel=1e-5)


def test_scalar_edges():
    # stable a: zero rate costs the open-loop error variance σ²θ/(1 − a²); R(D) clips at 0
    assert bound.rate_cost(0.5, 1.0, 2.0, [0.0])[0] == pytest.approx(2.0 / 0.75, rel=1e-6)
    assert scalar_rate_sdp(0.5, 1.0, 2.0, 10.0) == pytest.approx(0.0, abs=1e-6)
    # unstable a: below log₂|a| no finite cost (data-rate theorem)
    assert bound.rate_cost(1.2, 1.0, 2.0, [0.99 * math.log2(1.2)]) == [math.inf]
    with pytest.raises(ValueError):
        bound.rate_cost(1.2, 1.0, 2.0, [-1.0])


def test_monotone_and_above_j_uc():
    ss = bound.steady_state(scenario.load("paper-single"), "good")
    rates = [0.25, 0.5, 1, 2, 4, 8, 16, 24]
    lb = bound.lower_bound(ss, rates)
    assert all(v >= ss["J_uc"] for v in lb)
    assert all(b <= a * (1 + 1e-7) for a, b in itertools.pairwise(lb))
    assert lb[0] > 1.2 * ss["J_uc"] and lb[-1] == pytest.approx(ss["J_uc"], rel=1e-6)
    assert bound.lower_bound(ss, [0.0]) == [math.inf]  # A4's eigenvalues are all 1


def test_stacked_sensors_match_matrices():
    """A Scenario regime is the stacked C with block-diagonal W."""
    scn = scenario.load("paper-multi")
    s2 = bound.regimes(scn)["seg1"]
    assert s2 == (1.0, 30.0, 1.0, 30.0)
    a = bound.steady_state(scn, "seg1")
    b = bound.steady_state((scn.plant(), [s.C for s in scn.sensors], list(s2)))
    assert a["J_uc"] == pytest.approx(b["J_uc"], rel=1e-12)
    assert np.allclose(a["W_tilde"], b["W_tilde"])
    with pytest.raises(ValueError):
        bound.steady_state(scn, "nope")


def _cli(capsys, *argv):
    ap = argparse.ArgumentParser(prog="scc-net")
    cli_bound.add_bound_parser(ap.add_subparsers(dest="cmd"))
    rc = cli_bound.cmd_bound(ap.parse_args(["bound", *argv]))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("preset,names", [("paper-single", ["good", "bad"]),
                                          ("paper-multi", ["good", "bad", "seg1", "seg2", "seg3", "seg4"])])
def test_cli_table(capsys, preset, names):
    rc, out, err = _cli(capsys, "--scenario", preset, "--rates", "1,3")
    assert rc == 0, err
    lines = out.splitlines()
    head = next(i for i, l in enumerate(lines) if l.split()[:3] == ["regime", "sigma2", "J_uc"])
    assert lines[head].split()[3:] == ["R=1", "R=3"]
    rows = [l.split() for l in lines[head + 1: head + 1 + len(names)]]
    assert [r[0] for r in rows] == names
    for r in rows:
        j_uc, j1, j3 = map(float, r[2:5])
        assert j1 >= j3 >= j_uc > 0
    assert "good: valid lower bound" in out and "bad: NOT a lower bound" in out


def test_cli_json_orders_regimes(capsys):
    rc, out, err = _cli(capsys, "--scenario", "paper-multi", "--rates", "0.5,2", "--json")
    assert rc == 0, err
    res = json.loads(out)
    rows = {r["regime"]: r for r in res["regimes"]}
    assert res["rates"] == [0.5, 2.0] and res["sensors"] == 4
    for k in range(2):  # all-good <= every segment <= all-bad
        for name in ("seg1", "seg2", "seg3", "seg4"):
            assert rows["good"]["J_lb"][k] <= rows[name]["J_lb"][k] <= rows["bad"]["J_lb"][k]


@pytest.mark.parametrize("rates", ["a,b", "0", "-1,2", ""])
def test_cli_bad_rates(capsys, rates):
    rc, out, err = _cli(capsys, "--scenario", "paper-single", f"--rates={rates}")
    assert rc == 2 and err.startswith("scc-net: error: --rates") and out == ""


@pytest.mark.parametrize("r", [1, 2, 6])  # 3, 6 and 18 bits per slot on paper-single (N_z = 3)
def test_bound_lies_below_every_codec(r):
    """J_lb(R) of the good regime (the valid lower bound for the switching preset) is below the simulated
    cost of every compressed scheme, classical and shipped learned, at R = 3 r bits per slot."""
    import torch

    from scc_net.codecs.registry import LEARNED
    from scc_net.core.rng import draw_tapes
    from scc_net.rate.assemble import build
    from scc_net.core.sim import rollout

    torch.set_num_threads(1)
    scn = scenario.load("paper-single")
    R = scn.sensors[0].n_z * r
    J_lb = bound.lower_bound(scn, [R], "good")[0]
    est_lb = bound.estimation_bound(scn, [R])[1][0]
    rec_lb = bound.reconstruction_bound(scn, [R])[0]
    T = 200  # of the preset's 500: the loop settles within tens of slots, and the margin is 30 % at the least
    tapes = draw_tapes(scn, 11, 2, T)
    for scheme in ("pca", "dpcm", "dpcm-alloc-l1", "dpcm-alloc-l2", "sdp-dpcm", "sdp-dpcm-l2") + LEARNED:
        sys_, pol = build(scn, scheme, rate=r)
        ro = rollout(sys_, pol, tapes, T, hash_codewords=False)
        assert float(ro.bits.sum(-1).mean()) == R
        assert float(ro.cost.mean()) > J_lb, scheme
        assert float(ro.est.mean()) > est_lb, scheme  # L2's bound on est_mse
        assert float(ro.rec.mean()) > rec_lb, scheme  # L1's on rec_mse


def test_water_filling():
    """Reverse water-filling: equal variances share the bits; a weak component gets none until the level
    reaches it; R = 0 costs the total variance; the closed form of one component."""
    assert bound.water_filling(np.array([1.0, 1.0]), 1.0) == pytest.approx(2 * 0.5)
    assert bound.water_filling(np.array([4.0, 1.0]), 0.5) == pytest.approx(2.0 + 1.0)  # θ = 4·2^-1 = 2 > 1
    assert bound.water_filling(np.array([4.0, 1.0]), 3.0) == pytest.approx(2 * 2 * 2.0**-3)  # √4 · 2^(-2·3/2)
    assert bound.water_filling(np.array([3.0, 2.0]), 0.0) == 5.0
    assert bound.water_filling(np.array([5.0]), 2.5) == pytest.approx(5.0 * 2.0**-5)


def test_level_bounds_meet_their_limits():
    """L2's bound falls from its R = 0 side to tr(P)/n_x (the uncompressed filter's error) and lies above it; L1's
    from the innovation's variance (what nothing sent leaves) to 0 (y sent exactly): the all-good regime's
    floor, whatever the regime mix."""
    scn = scenario.load("paper-single")
    base, est = bound.estimation_bound(scn, [0.5, 2, 8, 64])
    ss = bound.steady_state(scn, "good")
    assert base == pytest.approx(np.trace(ss["P"]) / 8) and all(v > base for v in est)
    assert all(b < a for a, b in itertools.pairwise(est)) and est[-1] == pytest.approx(base, rel=1e-4)  # 8 bits a dim
    rec = bound.reconstruction_bound(scn, [0.0, 3, 18, 1000])
    assert all(b < a for a, b in itertools.pairwise(rec)) and rec[-1] < 1e-6
    C = scn.sensors[0].C
    S = C @ ss["P_pred"] @ C.T
    assert rec[0] == pytest.approx((np.trace(S) + 20 * (scn.noise.good + scn.noise.bad) / 2) / 20)
    assert [f for f, _ in bound.regime_mix(scenario.load("paper-multi"))] == [1 / 4] * 4  # its four segments


@pytest.mark.parametrize("level,head", [("L2", "tr(P)/n_x"), ("L1", "R=0")])
def test_cli_level(capsys, level, head):
    rc, out, err = _cli(capsys, "--scenario", "paper-single", "--rates", "3,6", "--level", level)
    assert rc == 0, err
    line = next(l.split() for l in out.splitlines() if l.split()[:2] == ["regime", "sigma2"])
    assert line[2:] == [head, "R=3", "R=6"] and out.startswith(f"{level} lower bound")


def test_bits_to_bound_matches_excess_to_excess():
    """R − R_lb where the bound's excess equals the scheme's paired excess; limits at both ends of the grid."""
    from scc_net.core.bound import bits_to_bound

    grid = np.array([1.0, 2.0, 4.0])
    excess = np.array([8.0, 4.0, 1.0])  # the bound's J_lb − J_uc, falling with R
    assert bits_to_bound(100.0 + 4.0, 100.0, grid, excess, 5.0) == (3.0, False)
    assert bits_to_bound(100.0 + 2.5, 100.0, grid, excess, 5.0) == (5.0 - 3.0, False)  # halfway from 2 to 4
    assert bits_to_bound(100.0 + 9.0, 100.0, grid, excess, 5.0) == (4.0, True)  # beyond the grid: at least
    assert bits_to_bound(100.0 + 0.5, 100.0, grid, excess, 5.0) == (None, False)  # as good as uc
