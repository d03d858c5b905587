"""A card's git_dirty says whether the library had uncommitted changes when the model was trained."""
from __future__ import annotations

import shutil
import subprocess

import pytest

from scc_net.core.provenance import git_state

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def test_git_state_sees_an_uncommitted_change_in_the_package(tmp_path):
    """The pathspec is the package folder itself: one named relative to it (`-- scc_net` from inside
    scc_net/, as the cards once asked) looked one level down and always answered clean."""
    pkg = tmp_path / "scc_net"
    pkg.mkdir()
    (pkg / "train.py").write_text("x = 1\n")
    (tmp_path / "README.md").write_text("readme\n")
    git = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)
    git("init", "-q")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "init", "--allow-empty")
    git("add", ".")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "files")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert git_state(pkg) == (head, False)
    (tmp_path / "README.md").write_text("changed outside the package\n")
    (pkg / "new.py").write_text("untracked\n")
    assert git_state(pkg) == (head, False)
    (pkg / "train.py").write_text("x = 2\n")
    assert git_state(pkg) == (head, True)


def test_git_state_outside_a_checkout(tmp_path):
    assert git_state(tmp_path) == (None, None)
