"""A user's own rate policy (`--policy package.module:ClassName`): the README's example runs in sim and in the
emulator's rate_agent service with the same codewords, meets its budget, and bad names are refused by name."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

from scc_net.assemble import resolve_policy
from scc_net.cli import main
from scc_net.scenario import load

README = Path(__file__).parents[1] / "README.md"


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    code = re.search(r"<!-- user-policy -->\n```python\n(.*?)```\n<!-- /user-policy -->", README.read_text(), re.S)
    assert code, "README lost its example policy"
    (tmp_path / "my_policies.py").write_text(code.group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    yield "my_policies:GoodFirst"
    sys.modules.pop("my_policies", None)


def _cli(capsys, *argv: str) -> dict:
    assert main(list(argv) + ["--json", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


def test_readme_policy_in_sim_and_emulator(capsys, tmp_path, user_module):
    args = ["--scenario", "paper-multi", "--policy", user_module, "--budget", "4", "--slots", "30", "--seed", "2"]
    ref = _cli(capsys, "sim", *args, "--episodes", "1")
    emu = _cli(capsys, "run", *args, "--mode", "lockstep", "--out", str(tmp_path / "runs"))
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert ref["bits_per_slot"] <= 4 * 1.01


def test_bad_user_policies_are_refused_by_name(user_module):
    scn = load("paper-multi")
    for policy, msg in (("no_such_module_y:Foo", "cannot import module 'no_such_module_y'"),
                        ("my_policies:Nope", "has no 'Nope'"),
                        ("my_policies:torch", "not a subclass of scc_net.policies.RatePolicy"),
                        ("my_policies:", "is not `package.module:ClassName`")):
        with pytest.raises(ValueError, match=re.escape(msg)):
            resolve_policy(scn, policy, None, 4.0)
    with pytest.raises(ValueError, match="needs --budget"):
        resolve_policy(scn, user_module, None, None)
