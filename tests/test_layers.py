"""The layer contract (pyproject.toml's [tool.importlinter]): each subpackage imports only those below it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run([str(LINT), "--config", str(tree / "pyproject.toml"), "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_package_keeps_its_layers():
    done = _lint(ROOT)
    assert done.returncode == 0, done.stdout[-3000:]
    assert "1 kept, 0 broken" in done.stdout


def test_an_upward_import_breaks_the_contract(tmp_path):
    """The same tree with core/sim.py importing the emulator: lint-imports names the import and fails."""
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    for pkg in ("scc_net", "services"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("models", "samples", "__pycache__"))
    sim = tmp_path / "scc_net" / "core" / "sim.py"
    sim.write_text(sim.read_text() + "\nfrom scc_net.emulator import wire  # noqa: E402\n")
    done = _lint(tmp_path)
    assert done.returncode == 1 and "scc_net.core.sim -> scc_net.emulator.wire" in done.stdout, done.stdout[-3000:]
