"""A user's own codec class (`--scheme package.module:ClassName`): docs/extending.md's example runs in sim and in the
emulator with the same codewords, and bad names are refused by name."""
from __future__ import annotations

import re
import sys

import pytest

from scc_net.core.scenario import load
from scc_net.codecs.schemes import codecs_for
from tests.conftest import cli_json, doc_module


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    doc_module(tmp_path, monkeypatch, "user-codec", "my_codecs")
    yield "my_codecs:Deviation"
    sys.modules.pop("my_codecs", None)


def test_doc_codec_in_sim_and_emulator(capsys, tmp_path, user_module):
    args = ["--scenario", "paper-multi", "--scheme", user_module, "--budget", "8", "--slots", "20", "--seed", "3"]
    ref = cli_json(capsys, "sim", *args, "--episodes", "1")
    emu = cli_json(capsys, "run", *args, "--mode", "lockstep", "--out", str(tmp_path / "runs"))
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert ref["bits_per_slot"] == 8.0


def test_bad_user_schemes_are_refused_by_name(user_module):
    scn = load("paper-single")
    for scheme, msg in (("no_such_module_x:Foo", "cannot import module 'no_such_module_x'"),
                        ("my_codecs:Nope", "has no 'Nope'"),
                        ("my_codecs:torch", "not a subclass of scc_net.Codec"),
                        (":Foo", "is not `package.module:ClassName`")):
        with pytest.raises(ValueError, match=re.escape(msg)):
            codecs_for(scheme, scn)
