"""Checkpoints: save/load round trips to the same codewords, mismatches are refused by name,
training resumes after a crash to the same weights, and the shipped models load."""
from __future__ import annotations

import json

import pytest
import torch

from scc_net.codecs import models, registry
from scc_net.cli.main import main
from scc_net.codecs.learned import LearnedCodec
from scc_net.codecs.schemes import codecs_for
from scc_net.core.policy import Fixed
from scc_net.core.rng import draw_tapes
from scc_net.core.scenario import dumps, load
from scc_net.core.sim import System, rollout, sha256_codewords
from scc_net.study.train import TrainConfig, train_codec

torch.set_num_threads(1)


def _sha(scn, codec, r=2, slots=12):
    ro = rollout(System(scn, [codec], budget=3.0 * r), Fixed(r, 1), draw_tapes(scn, 4, 3, slots), slots)
    return sha256_codewords(ro.codewords), float(ro.cost.mean())


@pytest.mark.parametrize("arch", ["gru", "ae"])
def test_checkpoint_round_trip_same_codewords(tmp_path, arch):
    scn = load("paper-single")
    torch.manual_seed(0)
    codec = LearnedCodec(20, 3, recurrent=registry.ARCHS[arch], y_scale=4.0)
    meta = models.meta_for(scn, 0, arch, "small", "L2", 4.0)
    models.save(tmp_path / "c.pt", codec, meta)
    back, meta2 = models.load(tmp_path / "c.pt", scn, 0)
    assert meta2 == meta
    assert _sha(scn, back) == _sha(scn, codec)


def test_mismatched_checkpoints_are_refused(tmp_path):
    single, multi = load("paper-single"), load("paper-multi")
    models.save(tmp_path / "single.pt", LearnedCodec(20, 3), models.meta_for(single, 0, "gru", "small", "L1", 1.0))
    with pytest.raises(ValueError, match="n_z = 3.*n_z = 1"):
        models.load(tmp_path / "single.pt", multi, 0)
    models.save(tmp_path / "m0.pt", LearnedCodec(20, 1), models.meta_for(multi, 0, "gru", "small", "L1", 1.0))
    with pytest.raises(ValueError, match="C_sha256"):  # same shapes, another sensor's C
        models.load(tmp_path / "m0.pt", multi, 1)
    with pytest.raises(ValueError, match="no such codec checkpoint"):
        models.load(tmp_path / "missing.pt", multi, 0)
    torch.save({"meta": {"format": "other"}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not an scc-net codec checkpoint"):
        models.load(tmp_path / "bad.pt")


def test_cli_names_a_missing_models_folder(capsys, tmp_path):
    rc = main(["sim", "--scenario", "paper-single", "--scheme", "gru-l3", "--models", str(tmp_path), "--episodes", "1",
               "--slots", "3", "--no-progress"])
    assert rc == 2
    assert "no such codec checkpoint" in capsys.readouterr().err


def _tiny_scenario(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(dumps(load("paper-single")).replace("slots = 500", "slots = 12"))
    return str(path)


def _cfg(scn_path, **kw):
    return TrainConfig(scenario=scn_path, sensor=0, arch="gru", level=kw.pop("level", "L2"), steps=4, batch=4,
                       slots=6, pool=4, eval_every=2, heldout=6, init="none", **kw)


def test_training_resumes_after_a_crash_to_the_same_weights(tmp_path, monkeypatch):
    scn_path = _tiny_scenario(tmp_path)
    clean = train_codec(_cfg(scn_path), tmp_path / "clean", progress=False)
    calls = {"n": 0}
    real = torch.nn.utils.clip_grad_norm_

    def crash_at_step_3(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", crash_at_step_3)
    with pytest.raises(KeyboardInterrupt):
        train_codec(_cfg(scn_path), tmp_path / "crashed", progress=False)
    folder = tmp_path / "crashed" / "paper-single" / "gru-l2"
    assert (folder / "s0.ckpt").is_file() and not (folder / "s0.pt").exists()
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", real)
    resumed = train_codec(_cfg(scn_path), tmp_path / "crashed", progress=False)
    a = torch.load(tmp_path / "clean/paper-single/gru-l2/s0.pt", weights_only=True)["state_dict"]
    b = torch.load(folder / "s0.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["heldout_eval"] == clean["heldout_eval"]
    card = json.loads((folder / "s0.json").read_text())
    assert card["steps"] == 4 and card["parameters"] > 0 and set(card["heldout_eval"]["by_bits_per_slot"]) == {
        "3", "6", "9", "12", "15", "18"}
    assert (folder / "s0.curve.png").is_file() and len((folder / "s0.curve.csv").read_text().splitlines()) == 3
    with pytest.raises(ValueError, match="different configuration"):  # a stale checkpoint is not silently reused
        torch.save({"config": {"steps": 99}}, folder / "s0.ckpt")
        train_codec(_cfg(scn_path), tmp_path / "crashed", progress=False)


def test_l3_on_a_sensor_blind_to_the_controlled_vehicle_keeps_its_weights(tmp_path):
    multi = tmp_path / "multi.toml"
    multi.write_text(dumps(load("paper-multi")).replace("slots = 500", "slots = 12"))
    card = train_codec(TrainConfig(scenario=str(multi), sensor=2, arch="gru", level="L3", steps=3, batch=2, slots=4,
                                   eval_every=1, heldout=6, init="none"), tmp_path, progress=False)
    assert card["steps"] == 0 and "autonomous" in card["note"]


@pytest.mark.parametrize("scheme", registry.LEARNED)
def test_shipped_paper_single_models_load_and_run(scheme):
    scn = load("paper-single")
    codec = codecs_for(scheme, scn)[0]
    sha, cost = _sha(scn, codec)
    assert cost > 0 and len(sha) == 64


@pytest.mark.parametrize("arch", ["gru", "kgru"])
@pytest.mark.parametrize("level", ["l1", "l2", "l3"])
def test_shipped_paper_multi_models_load(arch, level):
    scn = load("paper-multi")
    codecs = codecs_for(f"{arch}-{level}", scn)
    assert [c.n_z for c in codecs] == [1, 1, 1, 1]
