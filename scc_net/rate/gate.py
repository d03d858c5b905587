"""The one rule that switches a learned component on over the classical answer it started from.

A Kalman-aided codec's corrections (per rate r, `study.gate_codec.gate_rates`) and a cloned rate agent's
grants (per budget R, `gate_agent.gate_budgets`) are deployed only where held-out episodes of the gate's
own seed (`core.seeds.GATE_SEED`), run twice on the same noise (classical start, learned), show a paired
gain above GATE_SEMS standard errors; elsewhere the classical answer runs bit for bit. A mean that is
merely lower lets noise through, so the floor that training started from is what a user gets wherever a
gain was not shown.
"""
from __future__ import annotations

import math

import torch

GATE_SEMS = 2.0


def paired_gate(classical: torch.Tensor, learned: torch.Tensor) -> dict[str, float | bool]:
    """Per-episode losses (E,) of both on the same noise -> {gain, gain_sem, on}; gain = mean(classical − learned)."""
    diff = (classical - learned).double()
    gain = float(diff.mean())
    sem = float(diff.std(correction=1) / math.sqrt(len(diff))) if len(diff) > 1 else math.inf
    return {"gain": gain, "gain_sem": sem, "on": bool(gain > 0 and gain > GATE_SEMS * sem)}
