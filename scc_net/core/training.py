"""The steps every trainer shares (`train codec`, `train rate`): resuming, the shipped weights, the card, the curve.

A run checkpoints at every held-out evaluation, so one killed at any point starts again where it
stopped when started with the same configuration, and draws the same numbers it would have drawn.
The weights it ships are those of its best held-out evaluation, not its last; the card says how they
were made, and the curve (CSV and PNG) how training went.
"""
from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from scc_net.core.provenance import git_state
from scc_net.core.torchfile import save_atomic, torch_file


class Run:
    """One training run of `model`: its checkpoint file, its evaluations so far (`curve`), its best weights.

    `done` counts what the trainer counts (optimizer steps, episodes); `best` is
    {"at": done, "score": held-out score, "weights": state dict} or None; `extra` holds what else a
    trainer must resume (its reward normalizer, the clone). Config keys in `may_differ` may change
    between a run and its resumption (a run lengthened or cut short)."""

    KEYS = ("config", "model", "opt", "gen", "torch_rng", "done", "curve", "wall", "best", "extra")

    def __init__(self, ckpt: Path, config: dict, model: nn.Module, opt: torch.optim.Optimizer, gen: torch.Generator,
                 may_differ: tuple[str, ...] = (), unit: str = "step"):
        self.ckpt, self.config, self.model, self.opt, self.gen = Path(ckpt), config, model, opt, gen
        self.may_differ, self.unit = may_differ, unit
        self.curve: list[dict] = []
        self.done = 0
        self.best: dict | None = None
        self.extra: dict[str, Any] = {}
        self._wall0, self._t0 = 0.0, time.monotonic()

    def resume(self) -> bool:
        """Load the checkpoint if there is one (refused unless its configuration is this run's)."""
        if not self.ckpt.is_file():
            return False
        blob = torch_file(self.ckpt, "training checkpoint")
        theirs = blob.get("config") if isinstance(blob.get("config"), dict) else {}
        differ = sorted(k for k in {*theirs, *self.config} - set(self.may_differ) if theirs.get(k) != self.config.get(k))
        if differ:
            raise ValueError(f"{self.ckpt}: a checkpoint of a different configuration ({', '.join(differ)}); delete "
                             "it, use the same arguments or another --out")
        if any(k not in blob for k in self.KEYS):
            raise ValueError(f"{self.ckpt}: not a checkpoint of this trainer; delete it or use another --out")
        self.model.load_state_dict(blob["model"])
        self.opt.load_state_dict(blob["opt"])
        self.gen.set_state(blob["gen"])
        torch.set_rng_state(blob["torch_rng"])
        self.done, self.curve, self.best, self.extra = blob["done"], blob["curve"], blob["best"], blob["extra"]
        self._wall0, self._t0 = blob["wall"], time.monotonic()
        print(f"train: resuming {self.ckpt} at {self.unit} {self.done}", file=sys.stderr)
        return True

    def wall(self) -> float:
        """Seconds of training so far, across resumptions."""
        return self._wall0 + time.monotonic() - self._t0

    def offer(self, score: float) -> None:
        """The model's current weights become the ones to ship if `score` (held-out, lower is better) beats the best."""
        if self.best is None or score < self.best["score"]:
            self.best = {"at": self.done, "score": score,
                         "weights": {k: v.clone() for k, v in self.model.state_dict().items()}}

    def shipped(self) -> dict[str, torch.Tensor]:
        """The weights to ship: the best held-out ones, or the current ones where nothing was offered."""
        return self.best["weights"] if self.best is not None else self.model.state_dict()

    def evaluated(self, row: dict, score: float | None = None) -> None:
        """Add an evaluation to the curve (offering the weights when it has a score), then checkpoint."""
        self.curve.append(row)
        if score is not None:
            self.offer(score)
        self.save()

    def save(self) -> None:
        save_atomic(self.ckpt, {"config": self.config, "model": self.model.state_dict(), "opt": self.opt.state_dict(),
                                "gen": self.gen.get_state(), "torch_rng": torch.get_rng_state(), "done": self.done,
                                "curve": self.curve, "wall": self.wall(), "best": self.best, "extra": self.extra})

    def finish(self, path: Path, card: dict, curve: Curve) -> None:
        """Write the card (<path>.json) and the curve (<path>.curve.csv and .png); the checkpoint goes."""
        write_card(path, card)
        curve.write(path, self.curve)
        self.ckpt.unlink(missing_ok=True)


def provenance(argv: list[str] | None) -> dict[str, Any]:
    """The card's record of how a model was made: its command and the code's commit (dirty: uncommitted edits)."""
    commit, dirty = git_state()
    return {"command": "scc-net " + " ".join(argv) if argv else None, "git_commit": commit, "git_dirty": dirty}


def write_card(path: Path, card: dict) -> None:
    path.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")


@dataclass(frozen=True)
class Line:
    """One curve of a panel: y against x over the rows that have y, times `scale`."""

    x: str
    y: str
    label: str
    scale: float = 1.0


@dataclass(frozen=True)
class Panel:
    xlabel: str
    ylabel: str
    lines: tuple[Line, ...]
    yscale: str = "linear"


@dataclass(frozen=True)
class Curve:
    """How a trainer's curve is written: the CSV's columns (None: the last row's, nested values left out) and
    the PNG's panels, side by side under `title`."""

    title: str
    panels: tuple[Panel, ...]
    fields: tuple[str, ...] | None = None

    def write(self, path: Path, rows: list[dict]) -> None:
        """<path>.curve.csv, and <path>.curve.png where there is a row to plot."""
        fields = self.fields or tuple(k for k, v in (rows[-1] if rows else {}).items() if not isinstance(v, (dict, list)))
        if not fields:
            return
        with open(path.with_suffix(".curve.csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, restval="", extrasaction="ignore", lineterminator="\n")
            w.writeheader()
            w.writerows(rows)
        if rows:
            self._plot(path.with_suffix(".curve.png"), rows)

    def _plot(self, png: Path, rows: list[dict]) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(self.panels), figsize=(4.5 * len(self.panels) + 0.5, 3.2), squeeze=False)
        for ax, panel in zip(axes[0], self.panels):
            for line in panel.lines:
                have = [r for r in rows if line.y in r]
                ax.plot([r[line.x] for r in have], [r[line.y] * line.scale for r in have], label=line.label)
            ax.set(xlabel=panel.xlabel, ylabel=panel.ylabel, yscale=panel.yscale)
            ax.legend()
        fig.suptitle(self.title)
        fig.tight_layout()
        fig.savefig(png, dpi=110)
        plt.close(fig)
