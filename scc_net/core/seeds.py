"""Reserved seeds: the episodes of a fixed object or of a measurement that decides what ships.

Run seeds are small (0, 1, ...); these sit at the top of the 31-bit range, one each, so no run,
no training pool and no other measurement draws the same episodes (`rng.draw_tapes` keys every
stream by seed and episode). A held-out check that picked a checkpoint is never also the gate
that judges it, which would flatter the pick.
"""
from __future__ import annotations

PCA_FIT_SEED = 2**31 - 1  # the uncompressed episodes the `pca` codec is fitted on, once per scenario
CODEC_HELDOUT_SEED = 2**31 - 2  # codec training's held-out episodes (they pick the shipped weights)
RATE_HELDOUT_SEED = 2**31 - 3  # rate-agent training's held-out episodes (they pick the shipped weights)
GATE_SEED = 2**31 - 4  # the gates' paired episodes (`rate.gate`): a learned part goes on only where they show a gain

# Not a seed: behaviour cloning draws its episodes of the training seed from this index on, away from PPO's.
CLONE_EPISODE0 = 10**6
