"""The scenario schema's checks: each raises `ScenarioError` naming the key and the form it expects."""
from __future__ import annotations

import math
from typing import Any

import numpy as np


class ScenarioError(ValueError):
    """A scenario file or value that does not fit the schema."""


MISSING = object()


def take(d: dict, key: str, where: str, kind: type | tuple, default: Any = MISSING) -> Any:
    if key not in d:
        if default is MISSING:
            raise ScenarioError(f"{where}{key}: missing (expected {kind_name(kind)})")
        return default
    v = d[key]
    ok = isinstance(v, kind) and not (isinstance(v, bool) and bool not in as_tuple(kind))
    if float in as_tuple(kind) and isinstance(v, int) and not isinstance(v, bool):
        v, ok = float(v), True
    if not ok:
        raise ScenarioError(f"{where}{key}: expected {kind_name(kind)}, got {v!r}")
    return v


def as_tuple(kind: type | tuple) -> tuple:
    return kind if isinstance(kind, tuple) else (kind,)


def kind_name(kind: type | tuple) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a table", bool: "true/false"}
    return " or ".join(names.get(k, k.__name__) for k in as_tuple(kind))


def no_extra(d: dict, allowed: set[str], where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise ScenarioError(f"{where}{extra[0]}: unknown key (expected one of: {', '.join(sorted(allowed))})")


def positive(v: float, key: str, where: str, strict: bool = True) -> float:
    if not math.isfinite(v) or v < 0 or (strict and v == 0):
        raise ScenarioError(f"{where}{key}: expected a {'positive' if strict else 'non-negative'} number, got {v!r}")
    return v


def prob(v: float, key: str, where: str) -> float:
    if not 0.0 <= v <= 1.0:  # also rejects NaN
        raise ScenarioError(f"{where}{key}: expected a probability in [0, 1], got {v!r}")
    return v


def at_most(v: int, limit: int, key: str, where: str, what: str = "") -> int:
    """A size key within its limit from memory (`scenario.MAX_N_Y` and the others)."""
    if v > limit:
        raise ScenarioError(f"{where}{key}: expected at most {limit}{what} (a limit from memory), got {v!r}")
    return v


def finite(a: Any, bound: float = math.inf) -> bool:
    """A real number (not a bool), finite, of magnitude at most `bound`. TOML has nan and inf."""
    return isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) and abs(a) <= bound


def pair(d: dict, key: str, where: str) -> tuple[float, float]:
    v = take(d, key, where, list)
    if len(v) != 2 or not all(finite(a) for a in v):
        raise ScenarioError(f"{where}{key}: expected a list of 2 finite numbers [v_x, v_y], got {v!r}")
    return float(v[0]), float(v[1])




def matrix(v: Any, rows: int | None, cols: int | None, key: str, where: str, bound: float = math.inf) -> np.ndarray:
    """A list of `rows` rows of `cols` finite numbers (None: any positive count) as a float64 array."""
    shape = f"{rows if rows is not None else 'n'} x {cols if cols is not None else 'm'}"
    ok = isinstance(v, list) and v and all(isinstance(r, list) for r in v)
    if ok and rows is not None and len(v) != rows:
        raise ScenarioError(f"{where}{key}: expected {shape} (a list of {rows} rows), got {len(v)} rows")
    width = cols if cols is not None else (len(v[0]) if ok else 0)
    if ok and any(len(r) != width for r in v):
        bad = next(len(r) for r in v if len(r) != width)
        raise ScenarioError(f"{where}{key}: expected {shape}, got a row of {bad} entries")
    if not ok or not all(finite(a, bound) for r in v for a in r):
        raise ScenarioError(f"{where}{key}: expected {shape} finite numbers (a list of rows), got {v!r}"[:300])
    return np.array(v, dtype=float).reshape(len(v), width)


def vector(v: Any, n: int, key: str, where: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) != n or not all(finite(a) for a in v):
        raise ScenarioError(f"{where}{key}: expected a list of {n} finite numbers, got {v!r}"[:300])
    return np.array(v, dtype=float).reshape(n)


def weight(v: Any, n: int, key: str, where: str, definite: bool = False) -> np.ndarray:
    """A number (that times I) or an n x n symmetric positive semi-definite matrix (definite: positive
    definite), as a covariance or an LQR weight must be."""
    if finite(v):
        M = float(v) * np.eye(n)
    else:
        M = matrix(v, n, n, key, where)
    if n == 0:
        return M.reshape(0, 0)
    what = "positive definite" if definite else "positive semi-definite"
    scale = max(1.0, float(np.abs(M).max()))
    if not np.allclose(M, M.T, rtol=0.0, atol=1e-12 * scale):
        raise ScenarioError(f"{where}{key}: expected a symmetric {what} matrix, but it is not symmetric")
    lam = np.linalg.eigvalsh(0.5 * (M + M.T))
    if (lam.min() < -1e-12 * scale or (definite and lam.min() <= 1e-12 * scale)):
        raise ScenarioError(f"{where}{key}: expected a {what} matrix (or a {'positive' if definite else 'non-negative'} "
                            f"number), got one with eigenvalue {lam.min():.3g}")
    return M
