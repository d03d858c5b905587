"""Where things came from: a trained model's commit and whether the library had uncommitted changes (for
cards); the machine a recording was made on (its floats' last bits depend on it)."""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]  # the scc_net package


def git_state(where: Path = PACKAGE) -> tuple[str | None, bool | None]:
    """(HEAD, whether tracked files under `where` have uncommitted changes); (None, None) outside a git checkout.
    The pathspec is `where` itself ("." from inside it): a name relative to it would look one level down."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=where, check=True).stdout.strip()
    try:
        return git("rev-parse", "HEAD"), bool(git("status", "--porcelain", "--untracked-files=no", "--", "."))
    except (OSError, subprocess.CalledProcessError):
        return None, None


# ---------------------------------------------------------------- the machine a recording was made on

SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512vl", "avx512_vnni", "amx_tile")


def _cpuinfo() -> dict[str, str]:
    out: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if not line.strip():
                    break  # the first processor's block is enough
                out.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return out


def _build_blas(module) -> str:
    deps = module.show_config(mode="dicts").get("Build Dependencies", {})
    return " / ".join(f"{deps.get(k, {}).get('name', '?')} {deps.get(k, {}).get('version', '?')}" for k in ("blas", "lapack"))


def machine() -> dict[str, str]:
    """What decides the last bits of the run's floats: the CPU (BLAS and MKL pick kernels by its SIMD flags),
    numpy's and scipy's BLAS/LAPACK builds and the kernels they run, torch's MKL and CPU capability, threads."""
    import numpy as np
    import scipy
    import torch
    from threadpoolctl import threadpool_info

    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    loaded = [p for p in threadpool_info() if p.get("user_api") == "blas"]  # what this process has loaded so far
    mkl = torch.__config__.parallel_info()
    return {
        "cpu": info.get("model name") or platform.processor() or platform.machine(),
        "cpu_flags": " ".join(f for f in SIMD_FLAGS if f in flags),
        "numpy_blas": _build_blas(np),
        "scipy_blas": _build_blas(scipy),
        "blas_kernels": "; ".join(sorted({f"{p.get('internal_api')} {p.get('version')} {p.get('architecture')}"
                                          for p in loaded})),
        "blas_threads": str(max((p.get("num_threads", 0) for p in loaded), default="?")),
        "torch_cpu": torch.backends.cpu.get_cpu_capability(),
        "torch_mkl": next((ln.strip() for ln in mkl.splitlines() if "Math Kernel Library" in ln), "none"),
        "torch_threads": str(torch.get_num_threads()),
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", ""),
    }


# The kernels follow from the CPU and the builds. Thread counts are a process's setting, and what a process
# has loaded depends on what it imported: both recorded, neither compared.
MACHINE_KEYS = ("cpu", "cpu_flags", "numpy_blas", "scipy_blas", "torch_cpu", "torch_mkl", "openblas_coretype")


def same_machine(a: dict[str, str], b: dict[str, str]) -> bool:
    """Whether two fingerprints pick the same kernels (so their floats should agree bit for bit)."""
    return all(a.get(k) == b.get(k) for k in MACHINE_KEYS)


def describe(m: dict[str, str]) -> str:
    """One line: the CPU and the kernels."""
    return (f"{m.get('cpu', '?')} [{m.get('cpu_flags', '?')}], numpy {m.get('numpy_blas', '?')}, "
            f"torch {m.get('torch_cpu', '?')}")
