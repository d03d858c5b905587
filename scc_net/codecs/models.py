"""Trained codec checkpoints on disk: where they live, what they hold, and loading them safely.

Layout: <models>/<scenario name>/<scheme>/s<k>.pt with s<k>.json (the card) beside it,
one file per sensor k. A checkpoint records the sensor it was trained for (N_y, N_z
and the SHA-256 of its C), so a scenario that does not match is refused by name
instead of silently decoding garbage.
"""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from scc_net.codecs.classical import make_codec
from scc_net.codecs.kalman_aided import KalmanAided
from scc_net.codecs.learned import LearnedCodec
from scc_net.core.scenario import Scenario

FORMAT = "scc-net-codec/1"
# arch -> recurrent. gru/ae: the paper's GRU-AE and AE; kgru/kae: Kalman-aided, a correction on a classical code.
ARCHS = {"gru": True, "ae": False, "kgru": True, "kae": False}
KALMAN_AIDED = ("kgru", "kae")
LEVELS = ("L1", "L2", "L3")
LEARNED_SCHEMES = tuple(f"{a}-{lv.lower()}" for a in ARCHS for lv in LEVELS)
DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "models"  # package data: found from any install


def scheme_name(arch: str, level: str) -> str:
    return f"{arch}-{level.lower()}"


def model_path(models: Path | str | None, scn_name: str, scheme: str, s: int) -> Path:
    return Path(models or DEFAULT_MODELS) / scn_name / scheme / f"s{s}.pt"


def c_digest(C: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(C, dtype=np.float64).tobytes()).hexdigest()


SKIP_SCHEMES = ("dpcm", "dpcm-alloc", "dpcm-alloc-l1", "dpcm-alloc-l2", "sdp-dpcm", "sdp-dpcm-l2")


def skip_scheme(scn: Scenario, level: str) -> str:
    """The classical code a Kalman-aided codec starts from: the best one on the level's own metric, as
    measured (README, Kalman-aided codecs; 200 episodes). With one sensor that is sdp-dpcm at L3 (LQR
    cost), sdp-dpcm-l2 at L2 (est_mse; below dpcm-alloc-l2 at every rate), and at L1 dpcm-alloc-l1 (rec_mse),
    lower than every other classical code's at every rate.
    With several sensors dpcm: it beats sdp-dpcm at every level (sdp-dpcm's per-sensor increments are
    fused as if independent), and under `equal` at R = 2 it also beats dpcm-alloc-l1 on rec_mse (21.42
    against 21.57) and dpcm-alloc-l2 on est_mse (11.09 against 11.87), which win from R = 4 on; dpcm-alloc
    is dpcm at R <= 4, loses at 8 and wins at 16 on cost (no one code wins at every budget there)."""
    if scn.S > 1:
        return "dpcm"
    return {"L1": "dpcm-alloc-l1", "L2": "sdp-dpcm-l2", "L3": "sdp-dpcm"}[level]


def meta_for(scn: Scenario, s: int, arch: str, size: str, level: str, y_scale: float,
             base: str | None = None, memory: str = "path") -> dict[str, Any]:
    sen = scn.sensors[s]
    meta = {"format": FORMAT, "arch": arch, "size": size, "level": level, "scenario": scn.name, "sensor": s,
            "n_y": sen.n_y, "n_z": sen.n_z, "C_sha256": c_digest(sen.C), "y_scale": float(y_scale)}
    if arch in KALMAN_AIDED:
        meta["base"] = base or skip_scheme(scn, level)
        if meta["base"] not in SKIP_SCHEMES:
            raise ValueError(f"--base: expected one of {', '.join(SKIP_SCHEMES)}, got {meta['base']!r}")
    if ARCHS[arch] and arch in KALMAN_AIDED:
        meta["memory"] = memory  # `kalman_aided.Corrector`; a kgru checkpoint without the key has "path"
    return meta


def build_codec(meta: dict[str, Any], scn: Scenario | None = None, s: int | None = None) -> nn.Module:
    """A fresh codec of the checkpoint's kind; a Kalman-aided one needs the scenario and sensor of its skip path."""
    if meta["arch"] in KALMAN_AIDED:
        if scn is None or s is None:
            raise ValueError(f"a {meta['arch']} codec needs the scenario and sensor its {meta['base']} skip path codes")
        return KalmanAided(make_codec(meta["base"], scn, s), size=meta["size"], recurrent=ARCHS[meta["arch"]],
                           memory=memory_of(meta))
    return LearnedCodec(meta["n_y"], meta["n_z"], size=meta["size"], recurrent=ARCHS[meta["arch"]],
                        y_scale=meta["y_scale"], learned_w=meta["level"] != "L1")


def memory_of(meta: dict[str, Any]) -> str:
    """A Kalman-aided checkpoint's `kalman_aided.Corrector` layout: a kae's network is the "beside" layout
    without its memory term; a kgru card from before the key has "path"."""
    return "beside" if meta["arch"] == "kae" else meta.get("memory", "path")


def kgru_from_kae(kae: KalmanAided, meta: dict[str, Any], scn: Scenario, s: int) -> KalmanAided:
    """A kgru whose body and heads are this trained kae's and whose memory term is zero: the same codec bit for
    bit (`kalman_aided.Corrector`), so training from it starts where the kae ended."""
    kgru = build_codec(meta_for(scn, s, "kgru", meta["size"], meta["level"], meta["y_scale"], meta["base"], "beside"),
                       scn, s)
    missing, unexpected = kgru.load_state_dict(kae.state_dict(), strict=False)
    extra = [k for k in missing if k.split(".")[1] not in ("gru", "mem")]
    if unexpected or extra:
        raise ValueError(f"kgru_from_kae: the kae's weights do not fit (unexpected {unexpected}, missing {extra})")
    return kgru


def save(path: Path, codec: nn.Module, meta: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"meta": meta, "state_dict": codec.state_dict()}, tmp)
    tmp.replace(path)  # never a half-written checkpoint


def torch_file(path: Path, what: str = "checkpoint") -> dict[str, Any]:
    """The dict in a torch file, loaded with weights_only=True: a full pickle could run any code on load.

    A file that is not one (garbage, empty, truncated, or holding objects other than tensors and plain
    data) is refused in one line naming it; torch's own message would suggest turning weights_only off.
    """
    try:
        with warnings.catch_warnings():  # torch warns about a foreign file's pickle protocol before failing on it
            warnings.simplefilter("ignore")
            blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - zip, pickle, EOF and unsafe-type errors alike
        raise ValueError(f"{path}: not a readable {what} ({type(e).__name__}); delete or replace it") from None
    if not isinstance(blob, dict):
        raise ValueError(f"{path}: not a readable {what} (holds a {type(blob).__name__}, expected a dict)")
    return blob


def read(path: Path, fmt: str, what: str, trainer: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(blob, meta) of a torch file of format `fmt`; a missing or foreign file is refused by name."""
    if not path.is_file():
        raise ValueError(f"{path}: no such {what} (train one with `{trainer}`, or pass --models DIR)")
    blob = torch_file(path, what)
    meta = blob.get("meta", {})
    if not isinstance(meta, dict):
        meta = {}
    if meta.get("format") != fmt:
        raise ValueError(f"{path}: not an scc-net {what} (format {meta.get('format')!r}, expected {fmt!r})")
    return blob, meta


def load(path: Path, scn: Scenario | None = None, s: int | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """The codec in `path`; with (scn, s), refuse it unless it was trained for that sensor."""
    blob, meta = read(path, FORMAT, "codec checkpoint", "scc-net train codec")
    if scn is not None and s is not None:
        sen = scn.sensors[s]
        for key, want in (("n_y", sen.n_y), ("n_z", sen.n_z), ("C_sha256", c_digest(sen.C))):
            if meta[key] != want:
                raise ValueError(f"{path}: trained for sensor {meta['sensor']} of {meta['scenario']!r} with "
                                 f"{key} = {meta[key]}, but sensor {s} of scenario {scn.name!r} has {key} = {want}")
    codec = build_codec(meta, scn, s)
    state = blob["state_dict"]
    if meta["arch"] in KALMAN_AIDED and "active" not in state:  # trained before per-rate gates: on everywhere
        state = {**state, "active": torch.ones_like(codec.active)}
    codec.load_state_dict(state)
    codec.eval().requires_grad_(False)  # frozen: training re-enables gradients on what it loads
    return codec, meta


def load_scheme(scheme: str, scn: Scenario, models: Path | str | None = None) -> list[nn.Module]:
    """One trained codec per sensor for a learned scheme such as `gru-l3`."""
    return [load(model_path(models, scn.name, scheme, s), scn, s)[0] for s in range(scn.S)]


def write_card(path: Path, card: dict[str, Any]) -> None:
    path.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
