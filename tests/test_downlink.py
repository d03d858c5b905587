"""The scenario's downlink: dpcm codes against the fusion's own prior, so the multi-sensor
fusion is exactly a centralized Kalman filter fed the sensors' quantized projections."""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from scc_net.rate import assemble
from scc_net.record import recording
from scc_net.record import replay
from scc_net.core import rng
from scc_net.core import scenario
from scc_net.core import sim
from scc_net.core.scenario import ScenarioError

from .conftest import cli_json

torch.set_num_threads(1)


def two_sensors(downlink: bool = True) -> scenario.Scenario:
    """paper-multi's first two sensors (both see the controlled vehicle), with or without the downlink."""
    doc = tomllib.loads(scenario.preset_text("paper-multi"))
    doc["sensors"] = doc["sensors"][:2]
    for seg in doc["noise"].get("segments", []):
        seg["states"] = seg["states"][:2]
    doc["downlink"] = downlink
    return scenario.parse(doc)


@pytest.mark.parametrize("scheme", ["dpcm", "dpcm-alloc"])
def test_fusion_equals_a_centralized_kalman_filter(scheme):
    """Each slot: stack the sensors' projections H_s = D_sᵀ L_s⁻¹ C_s (the directions that got bits), their noise
    I − M_s + diag δ_b and their dequantized coefficients ĉ_s, run one textbook Kalman filter on them from x_0, and
    land on the fusion's x̂_t and Σ_t|t to 1e-8."""
    scn = two_sensors()
    sys_, _ = assemble.build(scn, scheme, budget=4.0)
    T, B = 40, 1
    tapes = rng.draw_tapes(scn, 5, B, T)
    st = sim.reset(sys_, torch.as_tensor(tapes.x0))
    m = {k: v.numpy() for k, v in sys_.m.items() if isinstance(v, torch.Tensor)}
    x, P = tapes.x0[0].copy(), scn.sigma0 * np.eye(8)
    x_des = tapes.x0[0].copy()
    r = torch.tensor([[2, 1]])
    for t in range(T):
        noise = sim.slot_noise(tapes, t)
        ys, ws = sim.observe(sys_, st.x, noise)
        H, R, z = [], [], []
        for s, codec in enumerate(sys_.codecs):
            enc, _ = codec.prior_state(st.x_prior, st.P_prior, st.x_des)
            q, _ = codec.encode(ys[s], ws[s], r[:, s], enc)
            slot = codec.prepare(ws[s], r[:, s], enc)
            p = slot.model
            sent = slot.bits[0] > 0
            H.append((p.D.transpose(-1, -2) @ p.Li @ codec.C)[0][sent].numpy())
            M = H[-1] @ P @ H[-1].T
            R.append(np.eye(len(M)) - M + np.diag(codec.mse[slot.bits[0][sent]].numpy()))
            z.append(codec.reconstruct(codec.from_wire(q, slot), slot)[0][sent].numpy())
        H, z = np.concatenate(H), np.concatenate(z)
        Rb = np.zeros((len(z), len(z)))
        i = 0
        for Rs in R:
            Rb[i:i + len(Rs), i:i + len(Rs)] = Rs
            i += len(Rs)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rb)
        x_post, P_post = x + K @ z, (np.eye(8) - K @ H) @ P
        st, out = sim.step(sys_, st, r, noise)
        np.testing.assert_allclose(out.x_hat[0].numpy(), x_post, rtol=0, atol=1e-8)
        np.testing.assert_allclose(st.P_post[0].numpy(), P_post, rtol=0, atol=1e-8)
        u = -m["K"] @ (x_post[:4] - x_des[:4])
        x, P = m["F"] @ x_post + m["G"] @ u + m["H"] @ x_des, m["F"] @ P_post @ m["F"].T + m["Q"]
        x_des = m["A"] @ x_des


def test_downlink_bits_are_counted():
    """2 S bits of flags, the payloads that counted and u as two float64, every slot."""
    scn = two_sensors()
    sys_, pol = assemble.build(scn, "dpcm", budget=4.0)
    ro = sim.evaluate(sys_, pol, 2, 0, 30)
    assert torch.equal(ro.downlink, torch.full((2,), 2 * 2 + 4 + 128.0, dtype=torch.float64))
    assert sim.metrics(ro, 0, 30)["downlink_bits_per_slot"] == 136.0
    sys_, pol = assemble.build(two_sensors(downlink=False), "dpcm", budget=4.0)
    ro = sim.evaluate(sys_, pol, 2, 0, 30)
    assert ro.downlink is None and "downlink_bits_per_slot" not in sim.metrics(ro, 0, 30)


def test_a_code_that_cannot_use_the_downlink_is_refused_by_name():
    with pytest.raises(ValueError, match="SDPDPCM cannot run with the scenario's downlink"):
        assemble.build(two_sensors(), "sdp-dpcm", budget=4.0)


def test_a_downlink_with_delayed_links_is_refused_by_key():
    doc = tomllib.loads(scenario.preset_text("paper-multi"))
    doc["downlink"] = True
    doc["sensors"][1]["link"] = {"delay": 1}
    with pytest.raises(ScenarioError, match=r"downlink: .*sensors\[1\]\.link\.delay = 1"):
        scenario.parse(doc)
    doc["downlink"] = "yes"
    with pytest.raises(ScenarioError, match="downlink: expected true/false"):
        scenario.parse(doc)


@pytest.mark.parametrize("scheme", ["dpcm", "dpcm-alloc"])
def test_emulator_equals_simulator_with_the_downlink(capsys, tmp_path, scheme):
    """Lockstep, with loss on sensor 0: each sensor's fusion replica, fed `fusion/downlink`, reaches the fusion's
    prior bit for bit, so the codewords, costs and downlink bits are the simulator's; the recording verifies."""
    doc = tomllib.loads(scenario.preset_text("paper-multi"))
    doc["downlink"] = True
    doc["sensors"][0]["link"] = {"loss": "bernoulli", "p": 0.3}
    path = tmp_path / "downlink.toml"
    path.write_text(scenario.dumps(scenario.parse(doc)))
    args = ["--scenario", str(path), "--scheme", scheme, "--policy", "greedy-l3", "--budget", "4", "--slots", "25"]
    emu = cli_json(capsys, "run", *args, "--out", str(tmp_path), "--record", str(tmp_path / "run.mcap"))
    ref = cli_json(capsys, "sim", *args, "--episodes", "1", "--no-paired")
    assert emu["shim"][0]["lost"] > 0
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-12)
    assert emu["downlink_bits_per_slot"] == ref["downlink_bits_per_slot"] > 132
    assert replay.verify(recording.read(tmp_path / "run.mcap"))["ok"]


# ---------------------------------------------------------------- the fusion's zoom

ZOOM = Path(__file__).parents[1] / "docs" / "scenes" / "cartpole-zoom.toml"


def test_zoom_is_refused_below_one_and_without_the_downlink():
    doc = tomllib.loads(ZOOM.read_text())
    doc["zoom"] = 0.5
    with pytest.raises(ScenarioError, match=r"^zoom: expected a number of at least 1 \(1: off\), got 0.5$"):
        scenario.parse(doc)
    doc["zoom"], doc["downlink"] = 2.0, False
    with pytest.raises(ScenarioError, match=r"^zoom: needs downlink = true"):
        scenario.parse(doc)


def _lost(scn: scenario.Scenario, scheme: str, budget: float, episodes: int = 8) -> tuple[int, float]:
    ro = sim.evaluate(*assemble.build(scn, scheme, "equal", budget=budget), episodes, 0)
    cost = ro.cost.numpy()
    return int((~(cost < 100)).sum()), float(np.median(cost))


@pytest.mark.parametrize("scheme", ["dpcm", "dpcm-alloc"])
def test_the_zoom_holds_the_cart_pole_where_fixed_cells_lose_it(scheme):
    """At 4 bits per slot (6 times the data-rate minimum) with the downlink: fixed cells lose the pole in most
    episodes (an overload the filter does not know of grows by the unstable mode); zooming out holds it in all,
    near uc's cost (0.099). Below the minimum nothing holds it."""
    zoom = scenario.load(str(ZOOM))
    fixed = scenario.parse({**tomllib.loads(ZOOM.read_text()), "zoom": 1.0})
    assert _lost(fixed, scheme, 4.0)[0] >= 3
    lost, median = _lost(zoom, scheme, 4.0)
    assert lost == 0 and median < 0.2
    assert _lost(zoom, scheme, 0.335)[0] == 8


def test_emulator_equals_simulator_with_the_zoom(capsys, tmp_path):
    """Each sensor's fusion replica zooms where the fusion does: the codewords are the simulator's, and the zoom
    acted in these slots (without it the codewords differ)."""
    args = ["--scenario", str(ZOOM), "--scheme", "dpcm", "--budget", "4", "--slots", "60"]
    emu = cli_json(capsys, "run", *args, "--out", str(tmp_path), "--record", str(tmp_path / "run.mcap"))
    ref = cli_json(capsys, "sim", *args, "--episodes", "1", "--no-paired")
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert replay.verify(recording.read(tmp_path / "run.mcap"))["ok"]
    fixed = tmp_path / "fixed.toml"
    fixed.write_text(ZOOM.read_text().replace("zoom = 2.0\n", ""))
    assert cli_json(capsys, "sim", *args[:1], str(fixed), *args[2:], "--episodes", "1", "--no-paired")[
        "codewords_sha256"] != ref["codewords_sha256"]
