"""The multi-process emulator: real processes, real Zenoh on loopback.

Each run spawns 7 + S Python processes, so the runs here are short (tens of slots).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scc_net.emulator import wire
from scc_net.cli.main import main

from .conftest import kill_run, run_processes

SLOTS = "25"


def _cli(capsys, *argv: str) -> dict:
    assert main(list(argv) + ["--json", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


def _leftovers(run_id: str) -> list[str]:
    """What names each live process of this run (`conftest.run_processes`)."""
    return list(run_processes(run_id).values())


@pytest.mark.parametrize("preset,scheme,rate", [
    ("paper-single", "dpcm", ["--rate", "2"]),
    ("paper-multi", "kgru-l3", ["--policy", "ppo-l3", "--budget", "4"]),  # the main job: agent (and its teacher) as in sim
    ("paper-multi", "gru-l3", ["--policy", "greedy-l3", "--budget", "4"]),  # a shipped learned codec
    ("paper-single", "sdp-dpcm", ["--rate", "2"]),
    ("paper-multi", "dpcm-alloc", ["--policy", "greedy-l3", "--budget", "4"]),  # greedy scores with the code's model
    ("paper-single", "kgru-l3", ["--rate", "2"]),  # Kalman-aided: the fusion decodes from the bytes alone
    ("paper-single", "kgru-l2", ["--rate", "1"]),  # over sdp-dpcm-l2: 3 bits over 8 directions, corrections on
    ("paper-multi", "kgru-l3", ["--budget", "6"]),
    ("paper-multi", "kgru-l1", ["--policy", "equal", "--budget", "2"]),  # one bit every other slot, corrections on
    ("cartpole", "dpcm", ["--rate", "2"]),  # a scene of one non-planar, unstable object (n_x = 4, n_u = 1)
    ("crossing", "dpcm-alloc", ["--policy", "greedy-l3", "--budget", "12"]),  # ten objects, six sensors, n_x = 28
])
def test_lockstep_equals_simulator(capsys, tmp_path, preset, scheme, rate):
    args = ["--scenario", preset, "--scheme", scheme, *rate, "--slots", SLOTS, "--seed", "7"]
    emu = _cli(capsys, "run", *args, "--mode", "lockstep", "--out", str(tmp_path))
    ref = _cli(capsys, "sim", *args, "--episodes", "1")
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert emu["est_mse"] == pytest.approx(ref["est_mse"], rel=1e-9)
    assert emu["rec_mse"] == pytest.approx(ref["rec_mse"], rel=1e-9)
    assert emu["bits_per_sensor"] == ref["bits_per_sensor"]
    for c in emu["shim"]:
        assert c["dropped"] == c["malformed"] == c["deadline_misses"] == 0
        assert c["offered_bits"] == c["admitted_bits"]
        assert c["header_bytes"] == (wire.CODEWORD_HEADER_BYTES + wire.ACK_BYTES) * int(SLOTS)  # codeword + ack
    assert not _leftovers(emu["run_id"])
    logs = Path(emu["run_dir"]) / "logs"
    assert emu["run_id"] in (logs / "fusion.log").read_text()


def lossy_scenario(folder: Path) -> Path:
    """paper-multi with Bernoulli loss and a 2-slot delay on sensor 0, Gilbert-Elliott loss and a 1-slot delay on 2."""
    text = (Path(__file__).parents[1] / "scc_net/core/presets/paper-multi.toml").read_text()
    text = text.replace('sees = ["vehicle"]\nn_z = 1\n', 'sees = ["vehicle"]\nn_z = 1\nlink = { loss = "bernoulli", p = 0.3, delay = 2 }\n', 1)
    text = text.replace('sees = ["autonomous"]\nn_z = 1\n',
                        'sees = ["autonomous"]\nn_z = 1\nlink = { loss = "gilbert-elliott", p_gb = 0.2, p_bg = 0.5, delay = 1 }\n', 1)
    path = folder / "lossy.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("scheme", ["dpcm", "sdp-dpcm", "kgru-l3"])
def test_impaired_links_match_simulator(capsys, tmp_path, scheme):
    """Seeded Bernoulli and Gilbert-Elliott loss and delays: the link service and fusion do what the simulator does,
    and each encoder re-runs a lost slot on the link's acknowledgement as the simulator's does."""
    args = ["--scenario", str(lossy_scenario(tmp_path)), "--scheme", scheme, "--budget", "8", "--slots", SLOTS]
    emu = _cli(capsys, "run", *args, "--out", str(tmp_path))
    ref = _cli(capsys, "sim", *args, "--episodes", "1")
    lost = [c["lost"] for c in emu["shim"]]
    assert lost[0] > 0 and lost[2] > 0 and lost[1] == lost[3] == 0
    assert emu["codewords_sha256"] == ref["codewords_sha256"]
    assert emu["lqr_cost"] == pytest.approx(ref["lqr_cost"], rel=1e-9)
    assert emu["rec_mse"] == pytest.approx(ref["rec_mse"], rel=1e-9)
    assert emu["est_mse"] == pytest.approx(ref["est_mse"], rel=1e-9)
    assert emu["bits_per_sensor"] == ref["bits_per_sensor"]


def test_bad_sensors_are_dropped_and_counted(capsys, tmp_path):
    m = _cli(capsys, "run", "--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "4", "--slots", SLOTS,
             "--fault", "1=garbage", "--fault", "3=over-budget", "--out", str(tmp_path))
    n = int(SLOTS)
    good, garbage, _, over = m["shim"]
    assert good["admitted_bits"] == n and good["malformed"] == good["dropped"] == 0
    assert garbage["malformed"] == n and garbage["admitted_bits"] == 0
    assert over["dropped"] == n and over["admitted_bits"] == 0 and over["offered_bits"] == 9 * n
    assert m["bits_per_sensor"] == [1.0, 0.0, 1.0, 0.0]  # what crossed the link
    assert m["slots"] == n and m["lqr_cost"] > 0


@pytest.mark.realtime
def test_realtime_counts_deadline_misses(capsys, tmp_path):
    m = _cli(capsys, "run", "--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "4", "--slots", "20",
             "--mode", "realtime", "--time-scale", "1.0", "--fault", "2=slow:0.08", "--out", str(tmp_path))
    slow = m["shim"][2]  # 80 ms late against a 50 ms deadline (half the 100 ms period): every slot
    assert slow["deadline_misses"] == 20 and slow["admitted_bits"] == 0
    # The others keep up but for a few slots: at this period a healthy link missed 0-2 of 20 with a busy loop
    # beside the ten processes on two cores; at half the period (a 25 ms deadline) 3 of 20 on an idle machine.
    assert max(m["shim"][s]["deadline_misses"] for s in (0, 1, 3)) <= 3
    assert m["wall_s"] >= 20 * 0.1


@pytest.mark.realtime
def test_late_codewords_leave_the_codec_in_step(capsys, tmp_path):
    """A dpcm codeword that misses its deadline would put encoder and decoder out of step for the rest of the
    run (LQR cost 3124 against 77 here without the acknowledgement). The link's acknowledgement keeps them in
    step."""
    # 100 ms slots: at 50 ms a loaded machine's healthy chain missed slots too, and the cost with them.
    args = ["--scenario", "paper-multi", "--scheme", "dpcm", "--budget", "8", "--slots", "150"]
    m = _cli(capsys, "run", *args, "--mode", "realtime", "--time-scale", "1.0", "--fault", "0=late:0.2",
             "--no-record", "--out", str(tmp_path))
    ref = _cli(capsys, "sim", *args, "--episodes", "1", "--no-paired")
    assert m["shim"][0]["deadline_misses"] >= 15
    assert m["lqr_cost"] < 3 * ref["lqr_cost"] and m["est_mse"] < 3 * ref["est_mse"]


@pytest.mark.realtime
def test_ctrl_c_during_start_up_shuts_everything_down(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "scc_net", "run", "--slots", "100000", "--budget", "4", "--out", str(tmp_path),
         "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
        preexec_fn=_interruptible)
    run_id = None
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not list(tmp_path.glob("*/logs/*.log")):
            time.sleep(0.1)
        run_id = next(tmp_path.iterdir()).name
        _ctrl_c(proc, run_id)
    finally:
        kill_run(proc, run_id)


@pytest.mark.realtime
def test_ctrl_c_shuts_everything_down(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "scc_net", "run", "--slots", "100000", "--budget", "4", "--mode", "realtime",
         "--out", str(tmp_path), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, preexec_fn=_interruptible)
    deadline = time.time() + 120
    run_id = None
    try:
        while time.time() < deadline:
            runs = list(tmp_path.iterdir())
            if runs and (runs[0] / "logs" / "plant.log").exists() and "ready" in (runs[0] / "logs" / "plant.log").read_text():
                run_id = runs[0].name
                break
            time.sleep(0.5)
        assert run_id, "services never became ready"
        assert _leftovers(run_id)
        time.sleep(1.0)
        _ctrl_c(proc, run_id)
    finally:
        kill_run(proc, run_id)


def _interruptible() -> None:
    """In the launcher's child before exec: Ctrl-C as a terminal gives it. A suite started in the background
    by a non-interactive shell (`pytest &`) passes SIGINT down ignored, and Python keeps it so."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _ctrl_c(proc: subprocess.Popen, run_id: str) -> None:
    """Ctrl-C to the launcher's terminal group: it exits 130 within a minute and leaves no process behind."""
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    assert proc.returncode == 130
    time.sleep(0.5)
    assert not _leftovers(run_id)
