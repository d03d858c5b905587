"""A user's own class named `package.module:ClassName` (a codec for --scheme, a rate policy for --policy).

The current directory is importable, as with `python -m`, so the emulator's services (started
from it) find the same module as `scc-net sim` does.
"""
from __future__ import annotations

import importlib
import os
import sys


def public_name(cls: type) -> str:
    """`scc_net.Codec` for a class of the package's public surface, else its module path."""
    import scc_net

    return f"scc_net.{cls.__name__}" if getattr(scc_net, cls.__name__, None) is cls else f"{cls.__module__}.{cls.__qualname__}"


def is_user_class(name: str) -> bool:
    return ":" in name


def user_class(spec: str, base: type, what: str) -> type:
    """The class named by `spec`, checked to be a subclass of `base`; errors name `what` (scheme, policy)."""
    mod_name, _, cls_name = spec.partition(":")
    if not mod_name or not cls_name:
        raise ValueError(f"{what}: {spec!r} is not `package.module:ClassName`")
    if "" not in sys.path and os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"{what} {spec!r}: cannot import module {mod_name!r} ({e})") from e
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise ValueError(f"{what} {spec!r}: module {mod_name!r} has no {cls_name!r}")
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise ValueError(f"{what} {spec!r}: {cls_name} is not a subclass of {public_name(base)}")
    return cls
