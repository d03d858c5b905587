"""A user's own rate policy (`--policy package.module:ClassName`): docs/extending.md's example runs in sim and in the
emulator's rate_agent service with the same codewords, meets its budget, and bad names are refused by name."""
from __future__ import annotations

import re
import sys

import pytest

from scc_net.rate.assemble import resolve_policy
from scc_net.core.scenario import load
from tests.conftest import cli_json, doc_module


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    doc_module(tmp_path, monkeypatch, "user-policy", "my_policies")
    yield "my_policies:GoodFirst"
    sys.modules.pop("my_policies", None)


def test_doc_policy_in_sim_and_emulator(capsys, tmp_path, user_module):
    args = ["--scenario", "paper-multi", "--policy", user_module, "--budget", "4", "--slots", "30", "--seed", "2"]
    ref = cli_json(capsys, "sim", *args, "--episodes", "1")
    emu = cli_json(capsys, "run", *args, "--mode", "lockstep", "--out", str(tmp_path / "runs"))
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert ref["bits_per_slot"] <= 4 * 1.01


def test_bad_user_policies_are_refused_by_name(user_module):
    scn = load("paper-multi")
    for policy, msg in (("no_such_module_y:Foo", "cannot import module 'no_such_module_y'"),
                        ("my_policies:Nope", "has no 'Nope'"),
                        ("my_policies:torch", "not a subclass of scc_net.RatePolicy"),
                        ("my_policies:", "is not `package.module:ClassName`")):
        with pytest.raises(ValueError, match=re.escape(msg)):
            resolve_policy(scn, policy, None, 4.0)
    with pytest.raises(ValueError, match="needs --budget"):
        resolve_policy(scn, user_module, None, None)
