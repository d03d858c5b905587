"""Exactness of what makes the simulator and the emulator's start-up fast (speed itself: bench/)."""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import torch

from scc_net.rate.assemble import build
from scc_net.core.rng import draw_tapes
from scc_net.core.rows import per_distinct_row
from scc_net.core.scenario import load
from scc_net.core.sim import rollout
from scc_net.emulator.spawn import Service

from .conftest import cli_json


def test_per_distinct_row_computes_each_distinct_row_once_and_changes_no_bit():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(3, 6, 6, generator=g, dtype=torch.float64)
    pick = torch.tensor([0, 1, 0, 2, 2, 0, 1, 0])
    A, r = base[pick] @ base[pick].transpose(-1, -2) + torch.eye(6, dtype=torch.float64), pick % 2
    seen = []

    def fn(A, r):
        seen.append(A.shape[0])
        return torch.linalg.inv(A) * (1 + r)[:, None, None], [torch.linalg.cholesky(A)]

    got = per_distinct_row(fn, A, r)
    want = fn(A, r)
    assert seen == [3, 8]  # 3 distinct rows (r follows A), then the plain call
    assert torch.equal(got[0], want[0]) and torch.equal(got[1][0], want[1][0])
    same = per_distinct_row(fn, A[:1].expand(5, 6, 6), r[:1].expand(5))
    assert seen[-1] == 1 and torch.equal(same[0], fn(A[:5], torch.zeros(5, dtype=torch.int64))[0][:1].expand(5, 6, 6))


def test_a_shared_noise_schedule_gives_every_episode_the_bits_it_gets_alone():
    """paper-multi's noise follows a fixed schedule and `equal` grants the same rates everywhere, so the
    covariances are computed once for all rows: episode 0 of a batch of 64 is then episode 0 alone, to the
    last bit of x̂ (batched covariance products over differing rows would differ from B = 1 in the last bits)."""
    scn = load("paper-multi")
    sys_, pol = build(scn, "dpcm", policy="equal", budget=4.0)
    many = rollout(sys_, pol, draw_tapes(scn, 3, 64, 30), 30, record=True)
    one = rollout(sys_, pol, draw_tapes(scn, 3, 1, 30), 30, record=True)
    assert (many.traj["x_hat"][0] == one.traj["x_hat"][0]).all()
    assert many.codewords[0] == one.codewords[0]


def _wait(svc: Service, timeout: float = 30.0) -> int | None:
    deadline = time.time() + timeout
    while svc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    return svc.poll()


def test_forked_services_get_their_argv_cwd_environment_log_and_exit_code(tmp_path, monkeypatch):
    (tmp_path / "probe_mod.py").write_text(
        "import os, sys\nprint('argv', sys.argv[1:], 'cwd', os.getcwd(), 'tag', os.environ.get('PROBE_TAG'))\n"
        "sys.exit(int(sys.argv[1]))\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # set after the zygote started: must still reach the fork
    monkeypatch.setenv("PROBE_TAG", "t42")
    monkeypatch.chdir(tmp_path)
    svc = Service([sys.executable, "-m", "probe_mod", "3"], tmp_path / "probe.log")
    assert svc.pid != os.getpid() and _wait(svc) == 3 and svc.returncode == 3
    assert (tmp_path / "probe.log").read_text().strip() == f"argv ['3'] cwd {tmp_path} tag t42"


def test_a_killed_service_reports_the_signal_like_popen(tmp_path):
    (tmp_path / "sleeper.py").write_text("import time\ntime.sleep(60)\n")
    svc = Service([sys.executable, "-m", "sleeper"], tmp_path / "sleeper.log", {"PYTHONPATH": str(tmp_path)})
    time.sleep(0.3)
    assert svc.poll() is None
    os.killpg(svc.pid, signal.SIGKILL)  # its own session: the launcher signals the group
    assert _wait(svc) == -signal.SIGKILL


def test_sdp_tables_are_solved_once_then_read_back_bit_for_bit_and_a_damaged_entry_is_solved_again(
        tmp_path, monkeypatch):
    from scc_net.codecs import sdp_dpcm
    from scc_net.codecs.classical import make_codec

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    scn = load("paper-single")
    solve = sdp_dpcm._solve_tables
    sdp_dpcm._tables_of.cache_clear()
    first = make_codec("sdp-dpcm", scn, 0)
    (entry,) = (tmp_path / "scc-net").glob("sdp-dpcm-*.npz")

    def unsolvable(*a):
        raise AssertionError("solved again although the disk has the tables")

    sdp_dpcm._tables_of.cache_clear()
    monkeypatch.setattr(sdp_dpcm, "_solve_tables", unsolvable)
    again = make_codec("sdp-dpcm", scn, 0)
    assert torch.equal(again.H, first.H) and torch.equal(again.dir_bits, first.dir_bits)
    entry.write_bytes(b"\x00garbage")  # a damaged entry: solved again, and rewritten whole
    sdp_dpcm._tables_of.cache_clear()
    monkeypatch.setattr(sdp_dpcm, "_solve_tables", solve)
    third = make_codec("sdp-dpcm", scn, 0)
    assert torch.equal(third.H, first.H) and entry.stat().st_size > 1000
    sdp_dpcm._tables_of.cache_clear()


def _many_sensors(tmp_path, S: int):
    sensors = "\n".join(f'    {{ c_seed = {s + 1}, n_y = 20, sees = "{("ctl", "unctl")[s % 2]}", n_z = 1 }},'
                        for s in range(S))
    scn = tmp_path / f"sensors-{S}.toml"
    scn.write_text(f'name = "many"\ndescription = "{S} sensors"\nslots = 500\ndt = 0.1\nprocess_noise = 1.0\n'
                   f'sigma0 = 0.0001\nq_goal = 1.0\nr_goal = 1.0\nsensors = [\n{sensors}\n]\n\n[initial]\n'
                   f'velocity = "fixed"\nv_ctl = [1.0, 0.0]\nv_unctl = [0.0, 1.0]\n\n[noise]\nmodel = "markov"\n'
                   f'good = 1.0\nbad = 30.0\nstay = 0.9\n')
    return scn


def test_sixty_four_sensors_run_on_one_machine_and_equal_the_simulator(capsys, tmp_path):
    """64 sensors, forked from the zygote (sharing their pages) and hosted several to a process by default,
    start in seconds and code as the simulator does."""
    args = ["--scenario", str(_many_sensors(tmp_path, 64)), "--budget", "64", "--slots", "3"]
    emu = cli_json(capsys, "run", *args, "--no-record", "--out", str(tmp_path))
    ref = cli_json(capsys, "sim", *args, "--episodes", "1")
    assert emu["codewords_sha256"] == ref["codewords_sha256"] and emu["lqr_cost"] == ref["lqr_cost"]
    assert len(emu["shim"]) == 64 and all(c["admitted_bits"] == 3 for c in emu["shim"])


def test_sensors_hosted_four_to_a_process_code_as_one_each_and_as_the_simulator(capsys, tmp_path):
    """Each hosted sensor is a service of its own (session, credentials, key space): the same codewords and
    trajectory as a process each and as `sim`, and the run's logs say which process hosted which sensors."""
    args = ["--scenario", str(_many_sensors(tmp_path, 16)), "--budget", "32", "--slots", "20"]
    ref = cli_json(capsys, "sim", *args, "--episodes", "1", "--no-paired")
    for k, logs in ((4, ["sensors-0-3", "sensors-12-15", "sensors-4-7", "sensors-8-11"]),
                    (1, [f"sensor-{s}" for s in range(16)])):
        emu = cli_json(capsys, "run", *args, "--sensors-per-process", str(k), "--no-record", "--out", str(tmp_path / str(k)))
        assert emu["codewords_sha256"] == ref["codewords_sha256"] and emu["lqr_cost"] == ref["lqr_cost"], k
        assert emu["est_mse"] == ref["est_mse"]
        got = sorted(p.stem for p in Path(emu["run_dir"], "logs").glob("sensor*.log"))
        assert got == sorted(logs), k


def test_hosted_sensors_are_grouped_in_index_order_around_external_ones():
    from scc_net.emulator import dataflow
    from scc_net.emulator.launcher import default_per_process, processes

    names = dataflow.node_names(6)
    got = processes(names, 4, ["sensor-1"])
    assert {k: v for k, v in got.items() if k.startswith("sensor")} == {
        "sensors-0-4": ["sensor-0", "sensor-2", "sensor-3", "sensor-4"], "sensor-5": ["sensor-5"]}
    assert set(got) - {"sensors-0-4", "sensor-5"} == {n for n in names if not n.startswith("sensor")}
    assert [default_per_process(S, cores=2) for S in (4, 8, 9, 64, 256)] == [1, 1, 2, 8, 32]
