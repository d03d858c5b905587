"""Where a Kalman-aided codec's corrections are deployed: per rate, over its skip path, by the paired rule of
`rate.gate`. Training gates the weights it ships (`train.train_codec`); `scc-net train regate` gates a trained
codec again without retraining."""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from scc_net.codecs import models
from scc_net.codecs.registry import KALMAN_AIDED
from scc_net.core.scenario import MAX_BITS, Scenario
from scc_net.core.scenario import load as load_scenario
from scc_net.core.seeds import GATE_SEED
from scc_net.core.training import provenance, write_card
from scc_net.rate.gate import GATE_SEMS, paired_gate
from scc_net.study.losses import by_rate, episode_losses, time_shared, training_scenario

if TYPE_CHECKING:
    from scc_net.codecs.kalman_aided import KalmanAided


def gate_rates(codec: KalmanAided, level: str, scn: Scenario, episodes: int,
               seed: int = GATE_SEED, fractions: tuple[float, ...] = ()) -> dict[str, dict]:
    """Switch a Kalman-aided codec's corrections on at a rate only where they lower the level's held-out
    closed-loop loss significantly, and off (the skip path, bit for bit) elsewhere.

    At each r, `episodes` episodes of the gate's own seed (not the ones that picked the checkpoint, whose
    gains would be flattered by the pick) run twice on the same noise, corrections off and on; the gain is
    the mean over episodes of (skip path − corrected). On iff gain > 0 and gain > GATE_SEMS · its standard
    error (of the paired difference): a mean that is merely lower let noise through (README, Kalman-aided
    codecs). Returns, per r, both mean losses, the gain, its SEM and the decision.

    `fractions` (time-shared training rates below one bit, `PerEpisodeRate`) send their bits at r = 1 too, so
    r = 1's gate weighs them with r = 1 itself: `episodes` episodes of each schedule, the gain and its SEM
    over all of them pooled, and on only if, besides, no schedule alone loses significantly (gain below
    −GATE_SEMS SEM): one rate's gain never buys another's loss. Their own numbers are kept under `by_rate`.
    """
    out = {}
    with torch.no_grad():
        for r in range(1, MAX_BITS + 1):
            schedules = (*fractions, r) if r == 1 else (r,)
            loss = {on: [] for on in (False, True)}
            for on in (False, True):
                codec.active[r] = on
                for e in schedules:
                    loss[on].append(episode_losses(level, codec, scn, seed, episodes, scn.slots,
                                                   torch.full((episodes,), e)))
            skip, corrected = torch.cat(loss[False]), torch.cat(loss[True])
            g = paired_gate(skip, corrected)
            each = {str(e): paired_gate(a, b) for e, a, b in zip(schedules, loss[False], loss[True])}
            g["on"] = g["on"] and all(v["gain"] >= -GATE_SEMS * v["gain_sem"] for v in each.values())
            codec.active[r] = g["on"]
            out[str(r)] = {"skip_path": float(skip.mean()), "corrected": float(corrected.mean()), **g}
            if len(schedules) > 1:
                out[str(r)]["by_rate"] = {e: {"skip_path": float(a.mean()), "corrected": float(b.mean()),
                                              "gain": v["gain"], "gain_sem": v["gain_sem"]}
                                          for (e, v), a, b in zip(each.items(), loss[False], loss[True])}
    return out



def regate(path: Path, argv: list[str] | None = None) -> dict:
    """Re-run the per-rate gate of a trained Kalman-aided checkpoint without retraining (the weights stay), on
    the gate's own episodes (its card's `gate_eval`), and save the checkpoint with the new gates; the card's
    `gate` and `heldout_eval` are replaced, the old gate is kept under `regated`, with the command and commit.
    For checkpoints gated by another rule."""
    path = Path(path)
    card_path = path.with_suffix(".json")
    if not card_path.is_file():
        raise ValueError(f"{path}: no card {card_path.name} beside it (regate needs its held-out episodes)")
    card = json.loads(card_path.read_text())
    if card["arch"] not in KALMAN_AIDED:
        raise ValueError(f"{path}: a {card['arch']} codec; only {', '.join(KALMAN_AIDED)} have gates")
    full = load_scenario(card["config"]["scenario"])
    codec, meta = models.load(path, full, card["sensor"])
    scn = training_scenario(full, card["sensor"])
    episodes, seed = card["gate_eval"]["episodes"], card["gate_eval"]["seed"]
    before = card["gate"]
    card["gate"] = gate_rates(codec, card["level"], scn, episodes, seed, time_shared(card["config"].get("rates")))
    models.save(path, codec, meta)
    card["gate_eval"] = {"episodes": episodes, "seed": seed}
    held = card["heldout_eval"]
    held["by_bits_per_slot"] = by_rate(codec, scn, held["episodes"], held["seed"])
    card["regated"] = {**provenance(argv), "rule": f"on iff the paired held-out gain > 0 and > {GATE_SEMS:g} SEM "
                       "(gate_codec.gate_rates)", "gate_before": before}
    write_card(path, card)
    return card
