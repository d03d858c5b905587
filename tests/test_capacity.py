"""A scene too large for the machine is refused before start-up, in one line that names the limit."""
from __future__ import annotations

import resource

import pytest

from scc_net.cli.main import main
from scc_net.emulator import capacity


def test_a_run_over_the_memory_is_refused_before_any_service_starts(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(capacity, "available_mib", lambda: 400.0)  # paper-multi with its recorder: 10 services, about 550 MiB
    rc = main(["run", "--scenario", "paper-multi", "--budget", "4", "--slots", "3", "--out", str(tmp_path / "out"),
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err == ("scc-net: error: paper-multi (4 sensors): 10 services need about 550 MiB of memory "
                   "(25 MiB each, the launcher 300); 400 MiB are available\n")
    assert not list((tmp_path / "out").glob("*/spec.json"))  # no run was started


def _limits(monkeypatch, **lim) -> None:
    real = resource.getrlimit
    monkeypatch.setattr(resource, "getrlimit", lambda which: lim.get(
        {resource.RLIMIT_NPROC: "nproc", resource.RLIMIT_NOFILE: "nofile"}.get(which, ""), real(which)))


def test_the_process_and_descriptor_limits_are_named(monkeypatch):
    monkeypatch.setattr(capacity, "available_mib", lambda: 1e6)
    _limits(monkeypatch, nproc=(1000, 1000))
    with pytest.raises(ValueError, match=r"^many \(64 sensors\): 69 services run about 1680 threads; the process "
                       r"limit \(ulimit -u\) is 1000$"):
        capacity.check(69, 69, "many (64 sensors)")
    _limits(monkeypatch, nproc=(resource.RLIM_INFINITY, resource.RLIM_INFINITY), nofile=(256, 300))
    with pytest.raises(ValueError, match=r"needs about 478 file descriptors for 69 services; the limit \(ulimit -Hn\) is 300$"):
        capacity.check(69, 69, "many (64 sensors)")


def test_a_short_soft_descriptor_limit_is_raised_to_the_hard_one(monkeypatch):
    monkeypatch.setattr(capacity, "available_mib", lambda: 1e6)
    _limits(monkeypatch, nproc=(resource.RLIM_INFINITY, resource.RLIM_INFINITY), nofile=(256, 4096))
    got = []
    monkeypatch.setattr(resource, "setrlimit", lambda which, v: got.append((which, v)))
    capacity.check(69, 69, "many")
    assert got == [(resource.RLIMIT_NOFILE, (4096, 4096))]
    got.clear()
    capacity.check(9, 9, "paper-multi")  # 118 descriptors: the soft limit is enough
    assert got == []
