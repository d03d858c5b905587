"""A plain `pip install .` (not editable) carries the shipped models, the sample recording and the presets."""
from __future__ import annotations

import json
import os
import site
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_non_editable_install_runs_a_learned_scheme_with_the_shipped_model(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # nothing of the checkout on the path
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    # The dependencies are this environment's (no download): only scc-net itself is installed, from a wheel.
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "--no-index", "-w", str(tmp_path / "dist"), str(ROOT)], capture_output=True, text=True,
                           timeout=600)
    assert built.returncode == 0, built.stderr[-3000:]
    wheel, = (tmp_path / "dist").glob("scc_net-*.whl")
    installed = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                               env=env, capture_output=True, text=True, timeout=600)
    assert installed.returncode == 0, installed.stderr[-3000:]
    # Only now: pip must not see this environment's (editable) scc-net, and a path added by a .pth file does not
    # run that folder's own .pth hooks, so the installed copy is the one imported.
    Path(purelib, "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    where = subprocess.run([str(py), "-c", "import scc_net; print(scc_net.__file__)"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(purelib), where  # the installed copy, not the checkout
    ran = subprocess.run([str(venv / "bin" / "scc-net"), "sim", "--scenario", "paper-single", "--scheme", "kgru-l3",
                          "--rate", "2", "--episodes", "2", "--slots", "20", "--json", "--no-progress", "--no-paired"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0, ran.stderr[-3000:]
    assert json.loads(ran.stdout)["scheme"] == "kgru-l3"
    sample = subprocess.run([str(venv / "bin" / "scc-net"), "info", "--json",
                             str(Path(purelib, "scc_net", "samples", "paper-multi-dpcm-b6.mcap"))],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert sample.returncode == 0 and json.loads(sample.stdout)["slots_complete"] == 100, sample.stderr[-2000:]
