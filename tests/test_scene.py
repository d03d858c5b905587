"""Scenes of objects: the paper's presets as objects, any linear scene end to end, and each refusal by name."""
from __future__ import annotations

import tomllib

import numpy as np
import pytest
import scipy.linalg as sla

from scc_net.core import layout, scenario
from scc_net.core.bound import min_rate_bits
from scc_net.core.rng import draw_tapes
from scc_net.core.sim import evaluate, metrics, rollout
from scc_net.rate.assemble import build

from .conftest import cli_error

PAPER_FLAT = """name = "paper-multi"
slots = 500
dt = 0.1
process_noise = 1.0
sigma0 = 0.0001
q_goal = 1.0
r_goal = 1.0

[initial]
velocity = "fixed"
v_ctl = [1.0, 0.0]
v_unctl = [0.0, 1.0]
"""


def _sha(scn, scheme: str, slots: int = 30, **kw) -> str:
    sys_, pol = build(scn, scheme, **kw)
    ro = rollout(sys_, pol, draw_tapes(scn, 3, 2, slots), slots)
    return metrics(ro, 3, slots)["codewords_sha256"]


def test_paper_scene_from_flat_keys_equals_the_objects_preset():
    """The flat keys (the paper's plant) and the preset's [[objects]] give the same matrices and codewords."""
    preset = scenario.load("paper-multi")
    doc = tomllib.loads(scenario.preset_text("paper-multi"))
    flat = tomllib.loads(PAPER_FLAT) | {k: doc[k] for k in ("noise", "sensors")}
    for sen in flat["sensors"]:
        sen["sees"] = "ctl" if sen["sees"] == ["vehicle"] else "unctl"
    old = scenario.parse(flat)
    assert old.objects == preset.objects and old.sensors == preset.sensors
    a, b = old.plant(), preset.plant()
    for k in ("A", "F", "G", "H", "Q", "K", "S", "theta_x"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    for scheme, kw in (("uc", {"rate": 2}), ("dpcm", {"rate": 2}), ("sdp-dpcm", {"rate": 1})):
        assert _sha(old, scheme, **kw) == _sha(preset, scheme, **kw)


@pytest.mark.parametrize("name", scenario.PRESETS)
def test_layout_matches_the_plant(name):
    """The viewer's light layout (no torch) places every object where the plant does."""
    scn = scenario.load(name)
    parts = layout.parts(scn.source)
    assert [(p.name, p.start, p.n) for p in parts] == [(o.name, sl.start, o.n) for o, sl in
                                                        zip(scn.objects, scn.plant().slices)]


def _lti_doc(seed: int = 5, n: int = 6, m: int = 2) -> dict:
    g = np.random.default_rng(seed)
    A = g.standard_normal((n, n))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))  # stable: spectral radius 0.9
    return {"name": "lti6", "slots": 400, "dt": 0.1, "sigma0": 1e-9,
            "objects": [{"name": "plant", "controlled": True, "A": A.tolist(), "B": g.standard_normal((n, m)).tolist(),
                         "Q": 1.0, "R": 0.5, "process_noise": 0.1}],
            "noise": {"model": "markov", "good": 0.5, "bad": 0.5},
            "sensors": [{"C": g.standard_normal((n, n)).tolist(), "n_z": 1}]}


def _lqg_expected_cost(doc: dict) -> float:
    """The mean over the horizon of E[xᵀQx + uᵀRu] under the Kalman filter and u = -K x̂_t|t, from the
    plant's own Riccati equations: the control DARE for K, and the filter's covariance recursion from
    x_0 known, with the joint covariance of (x, x̂⁻) carried exactly slot by slot."""
    o, sen = doc["objects"][0], doc["sensors"][0]
    A, B, C = np.array(o["A"]), np.array(o["B"]), np.array(sen["C"])
    n, m = B.shape
    Q, R, W, V = np.eye(n), o["R"] * np.eye(m), o["process_noise"] * np.eye(n), doc["noise"]["good"] * np.eye(n)
    S = sla.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
    P_pred = doc["sigma0"] * np.eye(n)
    Z = np.zeros((2 * n, 2 * n))  # Cov(x_t, x̂⁻_t): x_0 = x̂⁻_0 = 0
    total = 0.0
    for _ in range(doc["slots"]):
        L = P_pred @ C.T @ np.linalg.inv(C @ P_pred @ C.T + V)
        M = np.block([[np.eye(n), np.zeros((n, n))], [L @ C, np.eye(n) - L @ C]])
        Lw = np.vstack([np.zeros((n, n)), L])
        post = M @ Z @ M.T + Lw @ V @ Lw.T  # Cov(x_t, x̂_t|t)
        total += np.trace(Q @ post[:n, :n]) + np.trace(K.T @ R @ K @ post[n:, n:])
        N = np.block([[A, -B @ K], [np.zeros((n, n)), A - B @ K]])
        Z = N @ post @ N.T + sla.block_diag(W, np.zeros((n, n)))
        P = P_pred - L @ C @ P_pred
        P_pred = A @ P @ A.T + W
    return total / doc["slots"]


def test_random_stable_lti_under_uc_has_the_lqg_cost():
    """A random stable 6-state scene under uc (the exact Kalman filter): the measured mean cost lies within
    4 standard errors of the LQG expectation computed here from the plant's own Riccati equations."""
    doc = _lti_doc()
    scn = scenario.parse(doc)
    E = 24
    ro = evaluate(*build(scn, "uc", rate=0), E, 1)
    cost = ro.cost.numpy()
    sem = cost.std(ddof=1) / np.sqrt(E)
    J = _lqg_expected_cost(doc)
    assert abs(cost.mean() - J) < 4 * sem, (cost.mean(), J, sem)
    assert sem < 0.05 * J  # the check has power: 4 SEM is under a fifth of the cost


def _horizon_cost(scn, scheme: str, slots: int, **kw) -> float:
    return float(evaluate(*build(scn, scheme, **kw), 4, 2, slots).cost.mean())


def test_cartpole_data_rate_limit():
    """uc holds the pole; at half the data-rate minimum every code loses it (the cost grows with the horizon)."""
    scn = scenario.load("cartpole")
    R_min = min_rate_bits(scn)
    assert R_min == pytest.approx(np.log2(np.exp(0.1 * np.sqrt(1.1 * 9.81 / 0.5))), rel=1e-9)
    assert _horizon_cost(scn, "uc", 400, rate=0) < 1.0
    assert _horizon_cost(scn, "uc", 400, rate=0) < 2 * _horizon_cost(scn, "uc", 100, rate=0)
    for scheme in ("dpcm", "sdp-dpcm", "dpcm-alloc"):
        short, long = (_horizon_cost(scn, scheme, T, policy="equal", budget=R_min / 2) for T in (60, 120))
        assert long > 100 * short > 100, (scheme, short, long)


OBJ = {"name": "cart", "controlled": True, "dynamics": "cartpole", "R": 0.1}
SEN = {"C": [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]], "n_z": 1}


def _doc(objects: list, sensors: list | None = None) -> dict:
    return {"objects": objects, "noise": {"model": "markov", "good": 1.0, "bad": 2.0}, "sensors": sensors or [SEN]}


@pytest.mark.parametrize("objects,sensors,key,words", [
    ([{"name": "a", "A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0], [0.0], [0.0]]}], [{"C": [[1.0, 0.0]], "n_z": 1}],
     "objects[0].B", "2 rows"),
    ([{"name": "a", "A": [[1.0, 0.0], [0.0, 1.0, 2.0]], "B": [[1.0], [0.0]]}], None, "objects[0].A", "row of 3"),
    ([{"name": "a", "A": [[float("nan")]], "B": [[1.0]]}], [{"C": [[1.0]], "n_z": 1}], "objects[0].A", "finite"),
    ([OBJ | {"process_noise": [[1.0, 2.0, 0, 0], [2.0, 1.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}], None,
     "objects[0].process_noise", "positive semi-definite"),
    ([OBJ | {"x0_cov": -1.0}], None, "objects[0].x0_cov", "positive semi-definite"),
    ([{"name": "a", "A": [[1.2, 0.0], [0.0, 0.5]], "B": [[0.0], [1.0]]}], [{"C": [[1.0, 1.0]], "n_z": 1}],
     "objects[0].B", "cannot be stabilised"),
    ([OBJ], [{"C": [[0.0, 1.0, 0.0, 0.0]], "n_z": 1}], "sensors", "no sensor sees the mode"),
    ([OBJ, OBJ | {"controlled": False}], None, "objects[1].name", "duplicate"),
    ([OBJ], [{"c_seed": 1, "n_y": 3, "sees": ["pole"], "n_z": 1}], "sensors[0].sees", "unknown object 'pole'"),
    ([OBJ | {"dynamics": "unicycle"}], None, "objects[0].dynamics", "unicycle"),
    ([OBJ | {"A": [[1.0]]}], None, "objects[0].A", "only used with dynamics"),
    ([OBJ | {"controlled": False, "policy": "none", "R": 1.0}], None, "objects[0].R", "policy"),
])
def test_bad_scenes_are_refused_by_name(capsys, tmp_path, objects, sensors, key, words):
    import tomli_w

    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(_doc(objects, sensors)))
    cli_error(capsys, ["sim", "--scenario", str(path), "--episodes", "1", "--slots", "2"], f"{key}:", words)


def test_legacy_keys_with_objects_are_refused(capsys, tmp_path):
    import tomli_w

    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(_doc([OBJ]) | {"q_goal": 2.0}))
    cli_error(capsys, ["sim", "--scenario", str(path), "--episodes", "1", "--slots", "2"], "q_goal:", "[[objects]]")


def test_continuous_time_is_held_for_dt():
    """Ac, Bc give the zero-order hold at dt: the cart-pole written out in continuous time is the built-in."""
    M, m, ln, g = 1.0, 0.1, 0.5, 9.81
    Ac = [[0, 1, 0, 0], [0, 0, -m * g / M, 0], [0, 0, 0, 1], [0, 0, (M + m) * g / (M * ln), 0]]
    Bc = [[0], [1 / M], [0], [-1 / (M * ln)]]
    a = scenario.parse(_doc([{"name": "cart", "Ac": Ac, "Bc": Bc, "R": 0.1}])).plant()
    b = scenario.parse(_doc([OBJ])).plant()
    np.testing.assert_allclose(a.A, b.A, rtol=1e-12)
    np.testing.assert_allclose(a.G, b.G, rtol=1e-12)


def test_bound_reports_the_data_rate_minimum(capsys):
    import json

    from scc_net.cli.main import main

    assert main(["bound", "--scenario", "cartpole", "--rates", "1,2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["min_rate_bits"] == pytest.approx(0.6702, abs=1e-4)
    assert main(["bound", "--scenario", "paper-multi", "--rates", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["min_rate_bits"] == 0.0


@pytest.mark.parametrize("name,n_x", [("cartpole", 4), ("crossing", 28)])
def test_the_rate_env_takes_its_sizes_from_the_scene(name, n_x):
    """The vector env's L3 observation is S + 3 + 3 n_x (+ the teacher's one-hots): sized by the scene, not the paper."""
    from scc_net.rate.envs import RateVectorEnv, n_features

    env = RateVectorEnv(name, "L3", num_envs=2, budget=4.0, horizon=6, codecs="dpcm")
    S = env.scn.S
    assert env.scn.n_x == n_x and env.single_observation_space.shape == (n_features("L3", S, n_x),) == (S + 3 + 3 * n_x,)
    obs, _ = env.reset(seed=0)
    obs, reward, *_ = env.step(np.ones((2, S), dtype=np.int64))
    assert obs.shape == (2, S + 3 + 3 * n_x) and np.isfinite(obs).all() and np.isfinite(reward).all()


def test_many_sensors_are_checked_without_a_rows_by_rows_matrix():
    """Every service parses the scene: the check that each unstable or marginal mode is seen must not build the
    full U of the SVD of every sensor's stacked rows (4 000 x 4 000 here, 128 MB in each of 205 processes: the
    machine's memory went at S = 192)."""
    import tracemalloc

    sensors = [{"c_seed": s + 1, "n_y": 20, "sees": ("ctl", "unctl")[s % 2], "n_z": 1} for s in range(200)]
    doc = {"name": "many", "slots": 10, "sensors": sensors, "noise": {"model": "markov", "good": 1.0, "bad": 30.0}}
    tracemalloc.start()
    try:
        scn = scenario.parse(doc)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert scn.S == 200 and peak < 20e6, peak


@pytest.mark.parametrize("shape", [(40, 6), (3, 6), (6, 6)])
def test_the_null_space_is_whole_for_tall_wide_and_square_matrices(shape):
    from scc_net.core.scene import _null

    g = np.random.default_rng(1)
    rows, n = shape
    M = g.standard_normal((rows, 3)) @ g.standard_normal((3, n))  # rank 3
    V = _null(M)
    assert V.shape == (n, n - 3)
    np.testing.assert_allclose(M @ V, 0.0, atol=1e-9)
    np.testing.assert_allclose(V.T @ V, np.eye(n - 3), atol=1e-9)


def test_a_codec_sees_the_controlled_object_wherever_it_sits_in_the_scene():
    """L3 training skips a sensor that sees no controlled state: found from the plant's controlled states, not from
    the paper's first four columns (an autonomous walker first, the cart after it)."""
    from scc_net.study.losses import sees_controlled, training_scenario

    walker = {"name": "walker", "controlled": False, "dynamics": "integrator", "policy": "none"}
    sensors = [{"C": [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]], "n_z": 1},  # the walker
               {"C": [[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]], "n_z": 1}]  # cart, pole
    scn = scenario.parse(_doc([walker, OBJ], sensors))
    assert [sees_controlled(training_scenario(scn, s)) for s in (0, 1)] == [False, True]
