"""`scc-net train codec`: one sensor's learned codec at one semantic level (the losses: `losses`).

The paper's codecs (gru, ae) start from random weights, or from the level below's checkpoint; the
Kalman-aided ones (kgru, kae) from their skip path, a classical code bit for bit, so that training can
only improve on it: the held-out best weights ship (step 0 among them), gated per rate (`gate_codec`).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from scc_net.codecs import models
from scc_net.codecs.kalman_aided import MEMORY
from scc_net.codecs.learned import LearnedCodec
from scc_net.codecs.registry import ARCHS, KALMAN_AIDED, scheme_name
from scc_net.core.levels import LEVELS, check_level
from scc_net.core.scenario import Scenario
from scc_net.core.scenario import load as load_scenario
from scc_net.core.seeds import CODEC_HELDOUT_SEED, GATE_SEED
from scc_net.core.training import Curve, Line, Panel, Run, provenance
from scc_net.study.gate_codec import gate_rates
from scc_net.study.losses import (Trajectories, by_rate, check_rates, collect, group_rates, heldout_rates, level_loss,
                                  sees_controlled, time_shared, training_scenario, y_scale)

DEFAULT_STEPS = {"L1": 300, "L2": 200, "L3": 300}
DEFAULT_LR = {"L1": 1e-3, "L2": 3e-4, "L3": 3e-4}
DATA = ("auto", "offline", "closed-loop")  # auto: offline for gru/ae, closed loop for kgru/kae (L1/L2; L3 is closed loop)
CURVE_FIELDS = ("step", "train_loss", "heldout_loss", "wall_s")


@dataclasses.dataclass
class TrainConfig:
    scenario: str = "paper-single"
    sensor: int = 0
    arch: str = "gru"
    level: str = "L1"
    size: str = "small"
    steps: int | None = None  # None: DEFAULT_STEPS[level]
    seed: int = 1
    batch: int = 64
    slots: int = 100  # backpropagation window, at a random offset in a full-length episode (truncated BPTT)
    pool: int = 256  # L1/L2: uncompressed full-length training episodes collected once
    lr: float | None = None
    eval_every: int = 50
    heldout: int = 36  # held-out episodes (r = 1..6, six each)
    gate_episodes: int = 128  # Kalman-aided: the gate's paired episodes per rate (`gate_codec.gate_rates`)
    rates: tuple[float, ...] | None = None  # bits per element drawn for training episodes (None: 1..6; `check_rates`)
    init: str = "auto"  # auto | none | kae | PATH  (auto: the level below for gru/ae; the skip path alone for kgru/kae)
    data: str = "auto"  # auto | offline | closed-loop  (L1/L2; auto: offline for gru/ae, closed loop for kgru/kae)
    base: str | None = None  # kgru/kae: the skip path, `registry.SKIP_SCHEMES` (None: `models.skip_scheme`)
    burn_in: int | None = None  # most slots before the window (None: anywhere in the episode for gru/ae, 50 for kgru/kae)
    share: int = 1  # closed loop: episodes per group sharing channel states, link losses and r (`shared_channels`)
    memory: str | None = None  # kgru: where its GRU sits (`kalman_aided.Corrector`; None: beside from a kae, else path)

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"--arch: expected one of {', '.join(ARCHS)}, got {self.arch!r}")
        if self.burn_in is None and self.arch in KALMAN_AIDED:
            self.burn_in = 50  # the skip path's covariances settle within tens of slots
        if self.rates is not None:
            self.rates = check_rates(tuple(self.rates))
        if self.memory is not None and self.memory not in MEMORY:
            raise ValueError(f"--memory: expected one of {', '.join(MEMORY)}, got {self.memory!r}")
        if self.data not in DATA:
            raise ValueError(f"--data: expected one of {', '.join(DATA)}, got {self.data!r}")
        check_level(self.level, "--level")
        self.steps = DEFAULT_STEPS[self.level] if self.steps is None else self.steps
        self.lr = DEFAULT_LR[self.level] if self.lr is None else self.lr
        if self.fractions and not closed_loop(self):
            raise ValueError(f"--rates: a fraction of a bit ({', '.join(map(str, self.fractions))}) is time-shared "
                             "in closed-loop training only (--data offline codes every slot)")
        if self.share != 1 and not closed_loop(self):
            raise ValueError(f"--share: groups share channels only in closed-loop training, not offline (got {self.share})")
        for k in ("steps", "batch", "slots", "pool", "eval_every", "heldout", "gate_episodes", "share"):
            if getattr(self, k) < (0 if k == "steps" else 1):
                raise ValueError(f"--{k.replace('_', '-')}: expected a positive integer, got {getattr(self, k)}")

    @property
    def fractions(self) -> tuple[float, ...]:
        return time_shared(self.rates)


def closed_loop(cfg: TrainConfig) -> bool:
    """Whether this configuration trains on closed-loop rollouts (else on offline uncompressed data)."""
    if cfg.level == "L3" or cfg.data == "closed-loop":
        return True
    return cfg.data == "auto" and cfg.arch in KALMAN_AIDED


def train_codec(cfg: TrainConfig, out: Path, progress: bool = True, argv: list[str] | None = None) -> dict:
    """Train one sensor's codec at one level; resumable from <out>/.../s<k>.ckpt, writes s<k>.pt + card + curve."""
    full = load_scenario(cfg.scenario)
    if not 0 <= cfg.sensor < full.S:
        raise ValueError(f"--sensor: expected 0..{full.S - 1} for {full.name!r}, got {cfg.sensor}")
    scn = training_scenario(full, cfg.sensor)
    path = Path(out) / full.name / scheme_name(cfg.arch, cfg.level) / f"s{cfg.sensor}.pt"
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    data, held = training_data(cfg, scn)
    init_from = init_source(cfg, path)
    codec, meta = initial_codec(cfg, full, scn, init_from, data)
    codec.train()
    steps, note = planned_steps(cfg, scn)
    run = Run(path.with_suffix(".ckpt"), dataclasses.asdict(cfg), codec, torch.optim.Adam(codec.parameters(), lr=cfg.lr),
              gen)
    run.resume()
    if cfg.arch in KALMAN_AIDED and not run.curve:
        # Step 0, the skip path, is a candidate: training can only improve on the classical code, as measured
        # on the held-out episodes.
        run.curve.append({"step": 0, "train_loss": float("nan"), "heldout_loss": heldout_loss(cfg, codec, scn, held),
                          "wall_s": 0.0})
        run.offer(run.curve[0]["heldout_loss"])
    optimise(run, cfg, scn, data, held, steps, progress)
    wall = run.wall()
    return ship(run, cfg, full, scn, path, meta, held, steps, wall, argv,
                {"init_from": str(init_from) if init_from else None, "note": note})


def training_data(cfg: TrainConfig, scn: Scenario) -> tuple[Trajectories | None, Trajectories | None]:
    """Offline training: the pool of uncompressed training episodes and the held-out ones (closed loop: none)."""
    if closed_loop(cfg):
        return None, None
    return collect(scn, cfg.seed, cfg.pool, scn.slots), collect(scn, CODEC_HELDOUT_SEED, cfg.heldout, scn.slots)


def init_source(cfg: TrainConfig, path: Path) -> Path | None:
    """The checkpoint training starts from (`--init`), or None for a fresh codec."""
    if cfg.init == "auto" and cfg.level != "L1" and cfg.arch not in KALMAN_AIDED:
        lower = path.parent.parent / scheme_name(cfg.arch, LEVELS[LEVELS.index(cfg.level) - 1]) / path.name
        return lower if lower.is_file() else None
    if cfg.init == "kae":  # a kgru from the trained kae of its level beside it in --out
        kae = path.parent.parent / scheme_name("kae", cfg.level) / path.name
        if cfg.arch != "kgru" or not kae.is_file():
            raise ValueError(f"--init kae: for --arch kgru with a trained kae in --out ({kae}); "
                             f"got --arch {cfg.arch}" + ("" if kae.is_file() else ", and no such file"))
        return kae
    return None if cfg.init in ("auto", "none") else Path(cfg.init)


def initial_codec(cfg: TrainConfig, full: Scenario, scn: Scenario, init_from: Path | None,
                  data: Trajectories | None) -> tuple[nn.Module, dict]:
    """(codec, its checkpoint meta) before the first step."""
    if init_from is not None:
        return _from_checkpoint(cfg, full, init_from)
    memory = cfg.memory or "path"
    if cfg.arch in KALMAN_AIDED:  # a fresh one is its skip path, bit for bit
        meta = models.meta_for(full, cfg.sensor, cfg.arch, cfg.size, cfg.level, 1.0, cfg.base, memory)
        return models.build_codec(meta, scn, 0), meta
    # a fresh codec's input scale: from the training pool, or (L3) a small uncompressed sample
    scale = y_scale(data if data is not None else collect(scn, cfg.seed, 64, scn.slots))
    codec = LearnedCodec(scn.sensors[0].n_y, scn.sensors[0].n_z, size=cfg.size, recurrent=ARCHS[cfg.arch],
                         y_scale=scale, learned_w=cfg.level != "L1")
    return codec, models.meta_for(full, cfg.sensor, cfg.arch, cfg.size, cfg.level, scale, cfg.base, memory)


def _from_checkpoint(cfg: TrainConfig, full: Scenario, init_from: Path) -> tuple[nn.Module, dict]:
    codec, init_meta = models.load(init_from, full, cfg.sensor)
    memory = cfg.memory or "path"
    if cfg.arch == "kgru" and init_meta["arch"] in KALMAN_AIDED:
        has = models.memory_of(init_meta)
        if cfg.memory not in (None, has):
            raise ValueError(f"--init {init_from}: gives a kgru with its memory {has}, not --memory {cfg.memory}")
        memory = has
    if (init_meta["arch"], cfg.arch) == ("kae", "kgru") and init_meta["size"] == cfg.size:
        codec = models.kgru_from_kae(codec, init_meta, full, cfg.sensor)  # that kae plus a memory at zero
    elif (init_meta["arch"], init_meta["size"]) != (cfg.arch, cfg.size):
        raise ValueError(f"--init {init_from}: a {init_meta['arch']}/{init_meta['size']} codec, "
                         f"expected {cfg.arch}/{cfg.size}" + (" or a kae of that size" if cfg.arch == "kgru" else ""))
    if cfg.arch in KALMAN_AIDED:
        codec.active.fill_(True)  # train at every rate; the gate at the end decides afresh
    else:
        codec.learned_w = cfg.level != "L1"
    codec.train().requires_grad_(True)
    return codec, models.meta_for(full, cfg.sensor, cfg.arch, cfg.size, cfg.level, init_meta["y_scale"],
                                  init_meta.get("base"), memory)


def planned_steps(cfg: TrainConfig, scn: Scenario) -> tuple[int, str | None]:
    """(optimizer steps, the card's note on why there are none)."""
    if cfg.level == "L3" and not sees_controlled(scn):
        # The LQR cost does not depend on a sensor that sees only the autonomous vehicle: its L3 gradient
        # is zero up to rounding, which Adam would amplify into noise. Keep the initial weights.
        return 0, "sensor sees only the autonomous vehicle: the L3 loss does not depend on its codec; weights = init"
    return cfg.steps, None


def heldout_loss(cfg: TrainConfig, codec: nn.Module, scn: Scenario, held: Trajectories | None) -> float:
    """The level's loss on the held-out episodes, full length, r = 1..6 in turn (and the fractions trained)."""
    with torch.no_grad():
        return float(level_loss(cfg.level, codec, scn, held, heldout_rates(cfg.heldout, cfg.fractions),
                                CODEC_HELDOUT_SEED, 0, 0, scn.slots))


def optimise(run: Run, cfg: TrainConfig, scn: Scenario, data: Trajectories | None, held: Trajectories | None,
             steps: int, progress: bool) -> None:
    """Adam steps up to `steps`, a held-out evaluation and a checkpoint every `eval_every` (a Kalman-aided codec
    offers its weights to be shipped at each)."""
    codec = run.model
    window = min(cfg.slots, scn.slots)
    max_t0 = scn.slots - window if cfg.burn_in is None else min(cfg.burn_in, scn.slots - window)
    bar = tqdm(total=steps, initial=run.done, desc=f"train {scheme_name(cfg.arch, cfg.level)} s{cfg.sensor}",
               unit="step", file=sys.stderr, disable=not progress)
    while run.done < steps:
        r = group_rates(cfg.batch, cfg.share, run.gen, cfg.rates)  # share 1: random_rates, the same draws
        idx = torch.randint(0, cfg.pool, (cfg.batch,), generator=run.gen)
        batch = None if data is None else Trajectories(**{k: v[idx] for k, v in dataclasses.asdict(data).items()})
        t0 = int(torch.randint(0, max_t0 + 1, (), generator=run.gen))
        loss = level_loss(cfg.level, codec, scn, batch, r, cfg.seed, run.done * cfg.batch, t0, window, cfg.share)
        run.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(codec.parameters(), 1.0)
        run.opt.step()
        run.done += 1
        bar.update()
        bar.set_postfix(loss=f"{loss.item():.4g}")
        if run.done % cfg.eval_every == 0 or run.done == steps:
            h = heldout_loss(cfg, codec, scn, held)
            run.evaluated({"step": run.done, "train_loss": loss.item(), "heldout_loss": h, "wall_s": run.wall()},
                          h if cfg.arch in KALMAN_AIDED else None)
    bar.close()


def ship(run: Run, cfg: TrainConfig, full: Scenario, scn: Scenario, path: Path, meta: dict,
         held: Trajectories | None, steps: int, wall: float, argv: list[str] | None, notes: dict) -> dict:
    """Save the shipped weights (the best held-out ones of a Kalman-aided codec, gated per rate; else the last),
    the card and the curve."""
    codec, best = run.model, run.best
    if best is not None:
        codec.load_state_dict(best["weights"])
    gate = gate_rates(codec, cfg.level, scn, cfg.gate_episodes, fractions=cfg.fractions) if cfg.arch in KALMAN_AIDED \
        else None
    codec.eval()
    models.save(path, codec, meta)
    if best is not None:
        final = best["score"]
    elif run.curve:  # the last evaluation already measured the final weights
        final = run.curve[-1]["heldout_loss"]
    else:  # an untrained codec: L1/L2 measure it, L3 has no offline held-out loss
        final = heldout_loss(cfg, codec, scn, held) if cfg.level != "L3" else None
    card = {
        "scheme": scheme_name(cfg.arch, cfg.level),
        **{k: meta[k] for k in ("scenario", "sensor", "arch", "size", "level", "n_y", "n_z")},
        **({"base": meta["base"]} if "base" in meta else {}),  # a Kalman-aided codec's skip path
        **provenance(argv),  # git_dirty: scc_net/ had uncommitted changes when this was trained
        "seed": cfg.seed, "config": dataclasses.asdict(cfg), "init_from": notes["init_from"],
        "steps": steps, "wall_time_s": round(wall, 1), "parameters": sum(p.numel() for p in codec.parameters()),
        "final_heldout_loss": final, "shipped_step": best["at"] if best is not None else steps,
        "gate": gate,  # Kalman-aided: per rate, the held-out losses of the skip path and the corrections, the paired gain
        "gate_eval": {"episodes": cfg.gate_episodes, "seed": GATE_SEED} if gate else None,
        "heldout_eval": {"episodes": cfg.heldout, "seed": CODEC_HELDOUT_SEED, "slots": scn.slots,
                         "by_bits_per_slot": by_rate(codec, scn, cfg.heldout)},
        "note": notes["note"],
    }
    title = f"{full.name} {card['scheme']} sensor {cfg.sensor} ({cfg.size})"
    run.finish(path, card, Curve(title, (Panel("step", "loss", (Line("step", "train_loss", "train (last batch)"),
                                                                Line("step", "heldout_loss", "held-out (r = 1..6)")),
                                               yscale="log"),), fields=CURVE_FIELDS))
    return card
