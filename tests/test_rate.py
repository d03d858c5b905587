"""Rate adaptation: the gymnasium environment, the budget guard, the greedy allocator and PPO."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

from scc_net.rate import agent, gate_agent, ppo
from scc_net.rate.envs import RateEnv, RateVectorEnv, n_features
from scc_net.core.policy import Fixed
from scc_net.rate.policies import BudgetGuard, make_teacher
from scc_net.rate.registry import agent_name
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import load, parse
from scc_net.rate.assemble import build
from scc_net.codecs.schemes import codecs_for
from scc_net.core.sim import System, rollout


@pytest.mark.parametrize("level", ["L1", "L2", "L3"])
def test_env_passes_gymnasium_checker(level):
    env = RateEnv(level=level, horizon=8, codecs="dpcm")
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (n_features(level, 4, 8),)


def test_vector_env_is_the_simulator():
    """Constant actions at exactly the budget keep V = 0, so the L3 reward is minus the simulator's cost."""
    scn = load("paper-multi")
    T, E = 12, 3
    env = RateVectorEnv(scn, "L3", E, budget=4.0, codecs="dpcm", horizon=T)
    env.reset(seed=5)
    total = np.zeros(E)
    for _ in range(T):
        _, rew, term, trunc, info = env.step(np.ones((E, 4), dtype=np.int64))
        total += rew
        assert (info["V"] == 0).all() and not term.any()
    assert trunc.all()
    ro = rollout(System(scn, codecs_for("dpcm", scn), budget=4.0), Fixed(1, 4), draw_tapes(scn, 5, E, T), T,
                 hash_codewords=False)
    np.testing.assert_allclose(-total / T, ro.cost.numpy(), rtol=1e-12)


def test_vector_env_autoresets_and_rejects_bad_actions():
    env = RateVectorEnv(num_envs=2, horizon=3, codecs="dpcm", budget=[2.0, 16.0])
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, n_features("L3", 4, 8)) and obs.dtype == np.float32
    assert set(info["budget"]) <= {2.0, 16.0}
    for _ in range(3):
        obs, rew, term, trunc, _ = env.step(env.action_space.sample())
    assert trunc.all()
    obs2, rew, term, trunc, _ = env.step(env.action_space.sample())  # next-step autoreset
    assert not trunc.any() and (rew == 0).all()
    assert (obs2[:, 4] == 0).all() and (obs2[:, 6] == 0).all()  # a fresh episode: V = 0, t/T = 0
    with pytest.raises(ValueError, match="action"):
        env.step(np.full((2, 4), 7))
    with pytest.raises(ValueError, match="budget"):
        RateVectorEnv(budget=100.0, codecs="dpcm")
    with pytest.raises(ValueError, match="level"):
        RateVectorEnv(level="L4", codecs="dpcm")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 6), min_size=4, max_size=4), st.floats(-50, 60), st.sampled_from([2.0, 4.0, 16.0]))
def test_budget_guard_never_lets_the_queue_pass_its_cap(r, V, R):
    n_z = torch.tensor([1, 1, 2, 1])
    prop = torch.tensor([r])
    out = BudgetGuard.cap(prop, torch.tensor([V], dtype=torch.float64), R, 100, n_z)
    spent = float((out * n_z).sum())
    assert (out <= prop).all() and (out >= 0).all()
    assert V + spent - R <= 0.01 * R * 100 + 1e-9 or spent == 0
    if V + float((prop * n_z).sum()) - R <= 0.01 * R * 100:
        assert torch.equal(out, prop)  # what fits is left alone


def test_greedy_meets_budget_and_l3_serves_the_controlled_vehicle():
    scn = load("paper-multi")
    T = 60
    sys_, pol = build(scn, "dpcm", "greedy-l3", budget=4.0, horizon=T)
    ro = rollout(sys_, pol, draw_tapes(scn, 0, 2, T), T, hash_codewords=False)
    per_ep = ro.bits.sum(-1)
    assert (per_ep <= 4.0 * 1.01 + 1e-9).all()
    share = ro.bits[:, :2].sum() / ro.bits.sum()
    assert share > 0.9  # sensors 3-4 see only the autonomous vehicle: worthless for the LQR cost


# Two sensors, one per vehicle, 50 slots, 1 bit per slot: the bit belongs to the controlled vehicle's sensor.
TINY = {"name": "tiny", "slots": 50, "noise": {"model": "markov", "good": 1.0, "bad": 30.0, "stay": 0.9},
        "sensors": [{"c_seed": 1, "n_y": 4, "sees": "ctl", "n_z": 1}, {"c_seed": 3, "n_y": 4, "sees": "unctl", "n_z": 1}]}


def _tiny(out, **kw):
    cfg = ppo.PPOConfig(level="L3", episodes=kw.pop("episodes", 10), num_envs=8, num_steps=10, num_minibatches=1, anneal_lr=False,
                        budgets=(1.0,), eval_episodes=8, eval_every=kw.pop("eval_every", 2), codecs="dpcm",
                        gate_episodes=8, **kw)
    return cfg, ppo.train_rate(cfg, out, progress=False, scn=parse(TINY))


def test_ppo_improves_on_a_tiny_problem(tmp_path):
    """The paper's recipe (random init): the deployed (guarded, mean-rate) policy's held-out LQR cost, before and
    after 10 episodes."""
    cfg, card = _tiny(tmp_path, init="none")
    scn = parse(TINY)
    torch.manual_seed(cfg.seed)  # the weights training started from
    before = ppo.heldout(agent.Agent(n_features("L3", 2, 8), 2, cfg.hidden), cfg, scn)[1.0]
    trained, _ = agent.load_agent(tmp_path / "tiny" / "ppo-scratch-l3-dpcm" / "agent.pt", scn)
    after = ppo.heldout(trained, cfg, scn)[1.0]
    assert after == card["selected_heldout"]["1"]
    assert after["loss"] < 0.8 * before["loss"]
    assert after["bits_per_slot"] <= 1.0 * 1.01
    assert (tmp_path / "tiny" / "ppo-scratch-l3-dpcm" / "agent.curve.png").is_file()
    assert not (tmp_path / "tiny" / "ppo-scratch-l3-dpcm" / "clone.pt").exists()


def test_cloned_agent_is_greedy_within_noise(tmp_path):
    """Behaviour cloning (--init greedy) on the tiny problem: the clone grants what greedy grants, and on held-out
    episodes of another seed its LQR cost is greedy's within noise (paired)."""
    _tiny(tmp_path, episodes=1, bc_episodes=10)
    scn = parse(TINY)
    tapes = draw_tapes(scn, 11, 32, scn.slots)
    runs = {}
    for pol in ("greedy-l3", "bc-l3-dpcm", "ppo-l3-dpcm"):
        sys_, policy = build(scn, "dpcm", pol, budget=1.0, models=tmp_path)
        runs[pol] = rollout(sys_, policy, tapes, scn.slots, hash_codewords=False, record=True)
    g, c = runs["greedy-l3"], runs["bc-l3-dpcm"]
    assert (c.traj["bits"] == g.traj["bits"]).mean() > 0.98
    d = (c.cost - g.cost).numpy()
    assert abs(d.mean()) <= max(3 * d.std(ddof=1) / len(d) ** 0.5, 0.01 * float(g.cost.mean()))
    assert (c.bits.sum(-1) <= 1.01).all()


@pytest.mark.parametrize("init", ["greedy", "none"])
def test_ppo_resumes_bit_identically(tmp_path, monkeypatch, init):
    """Killed at its second evaluation (with --init greedy: after cloning), started again: the same weights."""
    kw = {"episodes": 2, "eval_every": 1, "horizon": 20, "init": init, "bc_episodes": 1}
    _tiny(tmp_path / "a", **kw)
    calls = {"n": 0}
    real = ppo.heldout

    def dies_on_second(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(ppo, "heldout", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        _tiny(tmp_path / "b", **kw)
    monkeypatch.setattr(ppo, "heldout", real)
    _tiny(tmp_path / "b", **kw)
    name = agent_name("L3", "dpcm", init)
    for file in ("agent.pt",) + (("clone.pt",) if init == "greedy" else ()):
        a = torch.load(tmp_path / "a" / "tiny" / name / file, weights_only=True)["state_dict"]
        b = torch.load(tmp_path / "b" / "tiny" / name / file, weights_only=True)["state_dict"]
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_agent_checkpoint_is_checked(tmp_path):
    with pytest.raises(ValueError, match="no such rate agent"):
        agent.load_agent(tmp_path / "nope.pt")
    torch.save({"meta": {"format": "other"}}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not an scc-net rate agent"):
        agent.load_agent(tmp_path / "x.pt")


@pytest.mark.parametrize("argv,key", [
    (["train", "rate", "--budget", "four"], "--budget"),
    (["train", "rate", "--budget", "100"], "budget"),
    (["sim", "--policy", "ppo-l3", "--budget", "4", "--models", "/nonexistent"], "no such rate agent"),
    (["sim", "--policy", "greedy-l2"], "needs --budget"),
])
def test_rate_cli_rejects_bad_input(capsys, argv, key):
    from scc_net.cli.main import main

    assert main(argv + ["--no-progress"]) == 2
    assert key in capsys.readouterr().err


def test_an_untrained_aided_agent_is_its_teacher_only_where_it_realises_the_mode():
    """At step 0 an aided agent puts p ≈ 0.96 on its teacher's rate (κ₀ = 5). Deployed by its mean rate (the
    default) the other 4 % shifts its grants now and then; `sharp_mode` grants the teacher's rate exactly."""
    scn = load("paper-multi")
    torch.manual_seed(0)
    net = agent.Agent(n_features("L1", scn.S, scn.n_x, aided=True), scn.S, aided=True, kappa0=5.0)
    sys_, teacher = build(scn, "dpcm", "equal", budget=16.0)
    tapes = draw_tapes(scn, 3, 2, 60)
    ref = rollout(sys_, teacher, tapes, 60).bits
    got = {}
    for sharp in (False, True):
        pol = agent.PPOPolicy(net, "L1", 16.0, 60, scn, "equal", sys_.codecs)
        pol.sharp_mode = sharp
        got[sharp] = rollout(sys_, pol, tapes, 60).bits
    assert torch.equal(got[True], ref)
    assert not torch.equal(got[False], ref)


def test_a_gated_agent_is_its_teacher_where_off_and_itself_where_on():
    """The deployed agent's gate (`PPOPolicy.gate`): at a budget off the gate it grants its teacher's allocation
    bit for bit, at a budget on it its own (which, untrained, differs from the teacher: see above); with rows of
    both budgets in one batch each row follows its own budget."""
    scn = load("paper-multi")
    torch.manual_seed(0)
    net = agent.Agent(n_features("L1", scn.S, scn.n_x, aided=True), scn.S, aided=True, kappa0=5.0)
    tapes = draw_tapes(scn, 3, 2, 60)
    codecs = codecs_for("dpcm", scn)
    R = torch.tensor([16.0, 8.0], dtype=torch.float64)
    sys_ = System(scn, codecs, budget=R)

    def bits(pol):
        return rollout(sys_, pol, tapes, 60).bits

    teacher = bits(make_teacher("equal", "L1", scn, R, 60, codecs))
    free = bits(agent.PPOPolicy(net, "L1", R, 60, scn, "equal", codecs))
    off = bits(agent.PPOPolicy(net, "L1", R, 60, scn, "equal", codecs, gate=[]))
    on16 = bits(agent.PPOPolicy(net, "L1", R, 60, scn, "equal", codecs, gate=[16.0]))
    assert torch.equal(off, teacher)
    assert not torch.equal(free[0], teacher[0])
    assert torch.equal(on16[0], free[0]) and torch.equal(on16[1], teacher[1])
    with pytest.raises(ValueError, match="gate: only an agent with a teacher"):
        agent.PPOPolicy(net, "L1", R, 60, scn, None, codecs, gate=[16.0])


@pytest.mark.parametrize("classical,learned,on", [
    ([3.0, 3.0, 3.0], [3.0, 3.0, 3.0], False),  # the same grants: no gain, the classical answer runs
    ([3.0, 4.0, 5.0], [2.0, 3.1, 3.9], True),  # gain 1.0, SEM 0.03
    ([3.0, 4.0, 5.0], [1.0, 4.5, 5.2], False),  # gain 0.43, SEM 0.73: lower on average, not shown
    ([3.0, 4.0, 5.0], [4.0, 5.0, 6.0], False),  # worse
])
def test_the_gate_needs_a_gain_above_two_standard_errors(classical, learned, on):
    from scc_net.rate.gate import paired_gate

    g = paired_gate(torch.tensor(classical), torch.tensor(learned))
    assert g["on"] is on
    assert g["gain"] == pytest.approx(float(np.mean(np.subtract(classical, learned))))


def test_training_and_regate_write_the_gate_that_deployment_reads(tmp_path):
    """A cloned agent's card and agent.pt carry its gate; `load_policy` deploys it; `train regate` recomputes it
    (the same seed: the same gate) and keeps the old one; an agent without a teacher is refused by name."""
    from scc_net.cli.main import main

    scn = parse(TINY)
    _, card = _tiny(tmp_path, episodes=1, bc_episodes=2)
    path = tmp_path / "tiny" / "ppo-l3-dpcm" / "agent.pt"
    gate = card["gate"]["budgets"]
    assert set(gate) == {"1"} and card["gate"]["episodes_per_budget"] == 8
    _, meta = agent.load_agent(path, scn)
    assert meta["gate"] == gate
    pol = agent.load_policy("ppo-l3-dpcm", scn, 1.0, models=tmp_path)
    assert bool(pol.on.all()) == gate["1"]["on"]
    again = gate_agent.regate(path, episodes=8, scn=scn)
    assert again["gate"]["budgets"] == gate and again["regated"]["gate_before"] == card["gate"]
    assert "gate" not in agent.load_agent(path.with_name("clone.pt"), scn)[1]  # the clone stays the raw clone
    _tiny(tmp_path, episodes=1, init="none")
    with pytest.raises(ValueError, match="no teacher"):
        gate_agent.regate(tmp_path / "tiny" / "ppo-scratch-l3-dpcm" / "agent.pt", episodes=8, scn=scn)
    assert main(["train", "regate", str(tmp_path / "nope" / "agent.pt")]) == 2
