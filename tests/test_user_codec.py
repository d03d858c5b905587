"""A user's own codec class (`--scheme package.module:ClassName`): the README's example runs in sim and in the
emulator with the same codewords, and bad names are refused by name."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

from scc_net.cli import main
from scc_net.scenario import load
from scc_net.schemes import codecs_for

README = Path(__file__).parents[1] / "README.md"


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    code = re.search(r"<!-- user-codec -->\n```python\n(.*?)```\n<!-- /user-codec -->", README.read_text(), re.S)
    assert code, "README lost its example codec"
    (tmp_path / "my_codecs.py").write_text(code.group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    yield "my_codecs:Deviation"
    sys.modules.pop("my_codecs", None)


def _cli(capsys, *argv: str) -> dict:
    assert main(list(argv) + ["--json", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


def test_readme_codec_in_sim_and_emulator(capsys, tmp_path, user_module):
    args = ["--scenario", "paper-multi", "--scheme", user_module, "--budget", "8", "--slots", "20", "--seed", "3"]
    ref = _cli(capsys, "sim", *args, "--episodes", "1")
    emu = _cli(capsys, "run", *args, "--mode", "lockstep", "--out", str(tmp_path / "runs"))
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert ref["bits_per_slot"] == 8.0


def test_bad_user_schemes_are_refused_by_name(user_module):
    scn = load("paper-single")
    for scheme, msg in (("no_such_module_x:Foo", "cannot import module 'no_such_module_x'"),
                        ("my_codecs:Nope", "has no 'Nope'"),
                        ("my_codecs:torch", "not a subclass of scc_net.codecs.Codec"),
                        (":Foo", "is not `package.module:ClassName`")):
        with pytest.raises(ValueError, match=re.escape(msg)):
            codecs_for(scheme, scn)
