"""Torch files on disk: written whole or not at all, read without running anyone's code."""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch


def save_atomic(path: Path, obj: Any) -> None:
    """torch.save through a temporary file and a rename: a kill mid-write leaves the previous file whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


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
