"""Small helpers the command parsers share."""
from __future__ import annotations

import dataclasses


def defaults(cls: type) -> dict:
    """A config dataclass's field defaults, by name: what its command's flags default to."""
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def float_list(text: str, flag: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
