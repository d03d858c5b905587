"""Compute a batched function once per distinct batch row: the covariances that every episode shares.

A Kalman filter's covariances, and everything a predictive codec derives from them (bases,
gains, precisions), depend only on the noise states, the rates and what arrived, not on
the data. When episodes share those (paper-multi's noise follows a fixed schedule, and
`equal` or `fixed` grant the same rates everywhere), B episodes need the work of one.
`per_distinct_row` finds the distinct rows of the inputs by their exact bits, runs the
function on those alone and copies each result to the rows that share it. Every row gets
the very bits it would get computed alone (the code's batch invariance: a row's result
does not depend on the other rows of its batch), so this changes no codeword.
"""
from __future__ import annotations

from typing import Any, Callable

import torch

# Random odd multipliers for the row hash (fixed: determinism); collisions are checked, never trusted.
_MIX = torch.randint(1, 2**62, (4096,), generator=torch.Generator().manual_seed(0x5CC), dtype=torch.int64) | 1


def _bits(x: torch.Tensor) -> torch.Tensor:
    """(B, k) int64 of x's exact contents per row."""
    x = x.reshape(x.shape[0], -1)
    if x.dtype == torch.float64:
        return x.contiguous().view(torch.int64)
    return x.to(torch.int64)


def _map(f: Callable[[torch.Tensor], torch.Tensor], out: Any) -> Any:
    if isinstance(out, torch.Tensor):
        return f(out)
    if isinstance(out, tuple) and hasattr(out, "_fields"):  # a NamedTuple
        return type(out)(*(_map(f, o) for o in out))
    if isinstance(out, (tuple, list)):
        return type(out)(_map(f, o) for o in out)
    return out


def per_distinct_row(fn: Callable[..., Any], *xs: torch.Tensor) -> Any:
    """fn(*xs), with fn evaluated only on the distinct rows of xs (all (B, ...)); fn must be row-wise.

    Falls back to fn(*xs) for B = 1, when no other row equals row 0 or most rows differ, or when an input
    needs a gradient (every fallback gives the same bits, only slower when rows were shared after all)."""
    B = xs[0].shape[0]
    if B < 2 or any(x.requires_grad for x in xs):
        return fn(*xs)
    keys = [_bits(x) for x in xs]
    like_first = torch.stack([(k == k[:1]).all(-1) for k in keys]).all(0)  # (B,) rows equal to row 0
    if bool(like_first.all()):
        return _map(lambda o: o.expand(B, *o.shape[1:]), fn(*(x[:1] for x in xs)))
    if int(like_first.sum()) < 2:  # row 0 shares with no other row: take that as no sharing (a cheap guess)
        return fn(*xs)
    h = sum((k * _MIX[torch.arange(i, i + k.shape[1]) % _MIX.numel()]).sum(-1) for i, k in enumerate(keys))
    uniq, inv = torch.unique(h, return_inverse=True)  # h wraps modulo 2^64: a hash, checked below
    if uniq.numel() > B // 2:
        return fn(*xs)
    first = torch.full((uniq.numel(),), B, dtype=torch.int64).scatter_reduce(0, inv, torch.arange(B), "amin")
    if not all(bool((k[first][inv] == k).all()) for k in keys):  # a hash collision: compute every row
        return fn(*xs)
    return _map(lambda o: o[inv], fn(*(x[first] for x in xs)))
