"""Whether this machine can host a run's processes: checked before start-up, refused in one line.

A run has N = S + 5 services (+ 1 with the recorder), each with a Zenoh session of its own, in the launcher's
processes forked from the zygote: one a service, or several sensors to one (`--sensors-per-process`). Measured
here (lockstep, /proc/<pid>/smaps_rollup and /proc/<pid>/task): a process of one service holds 15 to 18 MiB of
private memory and 14 to 20 threads, one of 16 sensors 31 MiB and 120 threads (each sensor past the first about
1 MiB and 7 threads); the launcher (the run's Zenoh router) about 230 MiB, 17 threads, and 43 descriptors plus 4
a service. The figures below carry a margin over those. Without the check a scene too large fails minutes later,
as a service that never comes up.
"""
from __future__ import annotations

import resource

SERVICE_MIB = 25  # private memory of one service
LAUNCHER_MIB = 300
SERVICE_THREADS = 24  # a Zenoh session's runtime threads, and Python's
# A process that hosts several sensors (`--sensors-per-process`): what each one past the first adds.
HOSTED_MIB = 3
HOSTED_THREADS = 8
LAUNCHER_FDS = 64
FDS_PER_SERVICE = 6  # the router's sockets toward one client, and its log


def available_mib() -> float | None:
    """MemAvailable, in MiB (None where /proc/meminfo cannot be read)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def check(n_processes: int, n_services: int, what: str) -> None:
    """Raise ValueError, naming the limit, if `n_services` services in `n_processes` processes and the launcher
    do not fit here; raise the launcher's descriptor limit toward its hard limit where the soft one is short.
    `what`: the scene, for the message ("64 sensors")."""
    hosted = n_services - n_processes  # services beyond the first in a process that hosts several
    need_mib = LAUNCHER_MIB + n_processes * SERVICE_MIB + hosted * HOSTED_MIB
    have = available_mib()
    if have is not None and need_mib > have:
        raise ValueError(f"{what}: {_count(n_services, n_processes)} need about {need_mib:.0f} MiB of memory "
                         f"({_each(SERVICE_MIB, HOSTED_MIB, hosted)}, the launcher {LAUNCHER_MIB}); {have:.0f} MiB are "
                         "available")
    threads = (n_processes + 1) * SERVICE_THREADS + hosted * HOSTED_THREADS
    soft, _ = resource.getrlimit(resource.RLIMIT_NPROC)
    if soft != resource.RLIM_INFINITY and threads > soft:
        raise ValueError(f"{what}: {_count(n_services, n_processes)} run about {threads} threads; the process limit "
                         f"(ulimit -u) is {soft}")
    fds = LAUNCHER_FDS + n_services * FDS_PER_SERVICE
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and fds > soft:
        if hard != resource.RLIM_INFINITY and fds > hard:
            raise ValueError(f"{what}: the launcher needs about {fds} file descriptors for {n_services} services; "
                             f"the limit (ulimit -Hn) is {hard}")
        resource.setrlimit(resource.RLIMIT_NOFILE, (fds if hard == resource.RLIM_INFINITY else hard, hard))


def _count(n_services: int, n_processes: int) -> str:
    return f"{n_services} services" + ("" if n_processes == n_services else f" in {n_processes} processes")


def _each(first: int, more: int, hosted: int) -> str:
    return f"{first} MiB each" if hosted == 0 else f"{first} MiB a process and {more} a service more in it"
