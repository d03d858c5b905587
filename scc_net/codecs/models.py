"""Trained codec checkpoints on disk: where they live, what they hold, and loading them safely.

Layout: <models>/<scenario name>/<scheme>/s<k>.pt with s<k>.json (the card) beside it,
one file per sensor k. A checkpoint records the sensor it was trained for (N_y, N_z
and the SHA-256 of its C), so a scenario that does not match is refused by name
instead of silently decoding garbage.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from scc_net.codecs.classical import make_codec
from scc_net.codecs.kalman_aided import KalmanAided
from scc_net.codecs.learned import LearnedCodec
from scc_net.codecs.registry import ARCHS, KALMAN_AIDED, SKIP_SCHEMES
from scc_net.core.scenario import Scenario
from scc_net.core.torchfile import save_atomic, torch_file

FORMAT = "scc-net-codec/1"
DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "models"  # package data: found from any install


def model_path(models: Path | str | None, scn_name: str, scheme: str, s: int) -> Path:
    return Path(models or DEFAULT_MODELS) / scn_name / scheme / f"s{s}.pt"


def c_digest(C: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(C, dtype=np.float64).tobytes()).hexdigest()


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
        meta["memory"] = memory  # `kalman_aided.Corrector`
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
    without its memory term; a kgru's meta names its own, and "path" where it names none (the shipped
    paper-single kgru-l3 and paper-multi kgru-l2, kgru-l3)."""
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
    save_atomic(path, {"meta": meta, "state_dict": codec.state_dict()})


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
    codec.load_state_dict(blob["state_dict"])
    codec.eval().requires_grad_(False)  # frozen: training re-enables gradients on what it loads
    return codec, meta
