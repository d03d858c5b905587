"""How a command prints its result: one JSON object (--json), or an aligned table."""
from __future__ import annotations

import json
import math


def json_safe(v):
    """NaN and ±inf as null: JSON has no such numbers, and Python's json would print them bare."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    return v


def emit(m: dict, as_json: bool) -> None:
    print(json.dumps(json_safe(m), allow_nan=False), flush=True) if as_json else print_table(m)


def print_table(m: dict) -> None:
    w = max(len(k) for k in m)
    for k, v in m.items():
        if isinstance(v, float):
            v = f"{v:.6g}"
        elif isinstance(v, list) and all(isinstance(a, (int, float)) for a in v):
            v = "[" + ", ".join(f"{a:.4g}" for a in v) + "]"
        elif isinstance(v, (list, dict)):
            v = json.dumps(v)
        print(f"{k:<{w}}  {v}")
