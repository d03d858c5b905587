"""Scenario files: presets, round trip, explicit C, and errors that name the key."""
from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from scc_net.core import scenario
from scc_net.core.scenario import ScenarioError


@pytest.mark.parametrize("name", scenario.PRESETS)
def test_presets_load_and_roundtrip(name, tmp_path):
    scn = scenario.load(name)
    assert scn.name == name
    text = scenario.dumps(scn)
    again = scenario.parse(tomllib.loads(text))
    assert again == scn
    f = tmp_path / "x.toml"
    f.write_text(text)
    assert scenario.load(f) == scn
    assert scenario.load(str(f)) == scn
    assert scenario.dumps(again) == text


def test_scenario_equality_has_teeth():
    a, b = scenario.load("paper-multi"), scenario.load("paper-multi")
    assert a == b
    doc = copy.deepcopy(a.source)
    doc["sensors"][0]["c_seed"] = 99
    assert scenario.parse(doc) != a  # C differs
    doc = copy.deepcopy(a.source)
    doc["sensors"][1]["link"] = {"loss": "bernoulli", "p": 0.1}
    assert scenario.parse(doc) != a
    doc = copy.deepcopy(a.source)
    doc["noise"]["bad"] = 31.0
    assert scenario.parse(doc) != a
    assert scenario.load("paper-single") != a


def test_paper_single_preset():
    scn = scenario.load("paper-single")
    assert scn.S == 1 and scn.slots == 500 and scn.dt == 0.1
    s = scn.sensors[0]
    assert s.C.shape == (20, 8) and s.n_y == 20 and s.n_z == 3
    assert np.abs(s.C).max() <= 0.2 and np.abs(s.C).min() > 0  # uniform in [-0.2, 0.2], sees both
    np.testing.assert_array_equal(s.C, scenario.draw_C(0, 20, np.ones(8, dtype=bool)))
    assert (scn.noise.model, scn.noise.good, scn.noise.bad, scn.noise.stay) == ("markov", 1.0, 30.0, 0.9)
    assert [o.speed for o in scn.objects] == [1.0, 1.0]  # unit speed, random heading


def test_paper_multi_structure():
    scn = scenario.load("paper-multi")
    assert scn.S == 4
    for i, s in enumerate(scn.sensors):
        assert s.C.shape == (20, 8) and s.n_z == 1
        assert np.abs(s.C).max() <= 0.2
        if i < 2:
            assert np.all(s.C[:, 4:] == 0) and np.all(s.C[:, :4] != 0)
        else:
            assert np.all(s.C[:, :4] == 0) and np.all(s.C[:, 4:] != 0)
    # distinct sensors
    assert not np.array_equal(scn.sensors[0].C[:, :4], scn.sensors[1].C[:, :4])
    np.testing.assert_array_equal(np.concatenate([o.x0 for o in scn.objects]), [0, 0, 1, 0, 0, 0, 0, 1])
    g, b = False, True
    blocks = [[g, b, g, b], [g, b, b, g], [b, g, g, b], [b, g, b, g]]
    assert scn.noise.model == "schedule"
    assert scn.noise.segments == tuple((125, tuple(x)) for x in blocks)
    sched = scn.schedule(500)
    assert sched.shape == (500, 4) and sched.dtype == bool
    expected = np.repeat(np.array(blocks, dtype=bool), 125, axis=0)
    np.testing.assert_array_equal(sched, expected)
    # cycled past its end
    np.testing.assert_array_equal(scn.schedule(600)[500:], expected[:100])


def _base() -> dict:
    return {
        "name": "t",
        "slots": 50,
        "noise": {"model": "markov", "good": 1.0, "bad": 30.0},
        "sensors": [{"c_seed": 0, "n_y": 4, "n_z": 2}],
    }


def test_defaults():
    scn = scenario.parse(_base())
    assert (scn.dt, scn.sigma0) == (0.1, 1e-4)
    assert all(np.array_equal(o.W, np.eye(4)) and np.array_equal(o.Q, np.eye(4)) and np.array_equal(o.R, np.eye(2))
               for o in scn.objects)
    assert scn.noise.stay == 0.9 and scn.sensors[0].link == scenario.Link()


def test_explicit_C_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(
        'name = "explicit"\nslots = 10\n'
        '[noise]\nmodel = "schedule"\ngood = 0.5\nbad = 2\n'
        'segments = [{ slots = 3, states = ["good"] }, { slots = 2, states = ["bad"] }]\n'
        "[[sensors]]\nn_z = 1\nC = [[1, 0, 0, 0, 0, 0, 0, 0], [0, 0.5, 0, 0, 0, 0, 0, -2.5]]\n"
    )
    scn = scenario.load(f)
    np.testing.assert_array_equal(scn.sensors[0].C, [[1, 0, 0, 0, 0, 0, 0, 0], [0, 0.5, 0, 0, 0, 0, 0, -2.5]])
    assert scn.sensors[0].C.dtype == np.float64 and scn.sensors[0].n_y == 2
    assert scn.noise.bad == 2.0 and isinstance(scn.noise.bad, float)
    np.testing.assert_array_equal(scn.schedule(7)[:, 0], [False, False, False, True, True, False, False])
    assert scenario.parse(tomllib.loads(scenario.dumps(scn))) == scn


def _mut(path: list, value=None, delete=False) -> dict:
    doc = _base()
    d = doc
    for k in path[:-1]:
        d = d[k]
    if delete:
        del d[path[-1]]
    else:
        d[path[-1]] = value
    return doc


BAD = [
    ("missing n_z", _mut(["sensors", 0, "n_z"], delete=True), "sensors[0].n_z"),
    ("C row length", _mut(["sensors", 0], {"n_z": 1, "C": [[1, 2, 3]]}), "sensors[0].C"),
    ("C not numbers", _mut(["sensors", 0], {"n_z": 1, "C": [["a"] * 8]}), "sensors[0].C"),
    ("unknown top key", _mut(["colour"], "red"), "colour"),
    ("unknown sensor key", _mut(["sensors", 0, "gain"], 2), "sensors[0].gain"),
    ("noise.model", _mut(["noise", "model"], "gaussian"), "noise.model"),
    ("noise.model missing", _mut(["noise", "model"], delete=True), "noise.model"),
    ("schedule states count",
     _mut(["noise"], {"model": "schedule", "good": 1.0, "bad": 2.0,
                      "segments": [{"slots": 5, "states": ["good", "bad"]}]}), "noise.segments[0].states"),
    ("schedule states word",
     _mut(["noise"], {"model": "schedule", "good": 1.0, "bad": 2.0,
                      "segments": [{"slots": 5, "states": ["ok"]}]}), "noise.segments[0].states"),
    ("negative slots", _mut(["slots"], -5), "slots"),
    ("zero slots", _mut(["slots"], 0), "slots"),
    ("slots wrong type", _mut(["slots"], "many"), "slots"),
    ("slots bool", _mut(["slots"], True), "slots"),
    ("both C and c_seed", _mut(["sensors", 0], {"n_z": 1, "c_seed": 3, "C": [[0] * 8]}), "c_seed"),
    ("n_z > n_y", _mut(["sensors", 0, "n_z"], 5), "sensors[0].n_z"),
    ("negative noise", _mut(["noise", "bad"], -1.0), "noise.bad"),
    ("stay prob", _mut(["noise", "stay"], 1.5), "noise.stay"),
    ("no sensors", _mut(["sensors"], []), "sensors"),
    ("sees", _mut(["sensors", 0, "sees"], "left"), "sensors[0].sees"),
    ("link loss", _mut(["sensors", 0, "link"], {"loss": "sometimes"}), "sensors[0].link.loss"),
    ("velocity", _mut(["initial"], {"velocity": "fast"}), "initial.velocity"),
    ("fixed velocity pair", _mut(["initial"], {"velocity": "fixed", "v_ctl": [1.0], "v_unctl": [0, 1]}), "initial.v_ctl"),
]


@pytest.mark.parametrize("doc,key", [(d, k) for _, d, k in BAD], ids=[n for n, _, _ in BAD])
def test_bad_input_names_the_key(doc, key):
    with pytest.raises(ScenarioError) as ei:
        scenario.parse(doc)
    assert key in str(ei.value)
    assert isinstance(ei.value, ValueError)


def test_both_C_and_c_seed_names_both():
    with pytest.raises(ScenarioError) as ei:
        scenario.parse(_mut(["sensors", 0], {"n_z": 1, "c_seed": 3, "C": [[0] * 8]}))
    assert "C" in str(ei.value) and "c_seed" in str(ei.value)


def test_bad_toml_syntax(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text('name = "x"\nslots = = 3\n')
    with pytest.raises(ScenarioError, match="not valid TOML") as ei:
        scenario.load(f)
    assert str(f) in str(ei.value)


def test_nonexistent_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError) as ei:
        scenario.load(missing)
    assert str(missing) in str(ei.value)
    with pytest.raises(ScenarioError, match="paper-single"):
        scenario.load("paper-singel")
